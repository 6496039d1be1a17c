"""Input/output without ROS: Aria MPS/VRS readers, the CPF trajectory container, floor fit."""

from .floor import estimate_floor_z, fit_floor, FloorFit, PointCloud, read_points
from .trajectory import CpfTrajectory

__all__ = ["CpfTrajectory", "FloorFit", "PointCloud", "estimate_floor_z", "fit_floor",
           "read_points"]
