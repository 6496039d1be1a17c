# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
The CPF trajectory the estimator consumes: stamped world poses of the central pupil frame.

Kept independent of ROS and of the Aria SDK so that bags, tests and the offline pipeline share
one validated container. Poses are wxyz_xyz 7-vectors (quaternion w, x, y, z, then translation in
metres) as in the EgoAllo reference; ``T_world_cpf`` maps CPF coordinates to world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import zipfile
import zlib

import numpy as np

#: npz keys (``Ts_world_cpf`` matches the reference's naming).
NPZ_KEYS = ("timestamps_ns", "Ts_world_cpf", "floor_z")


def validate_poses(T: np.ndarray, name: str = "poses", unit_tol: float = 1e-3) -> None:
    """Raise ValueError unless ``T`` is a finite (N, 7) wxyz_xyz array with unit quaternions."""
    if T.ndim != 2 or T.shape[1] != 7:
        raise ValueError(f"{name}: expected shape (T, 7) wxyz_xyz, got {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = np.flatnonzero(~np.all(np.isfinite(T), axis=1))
        raise ValueError(f"{name}: NaN/inf in {bad.size} pose(s), first at index {bad[0]}")
    norms = np.linalg.norm(T[:, :4], axis=1)
    if T.shape[0] and np.max(np.abs(norms - 1.0)) > unit_tol:
        i = int(np.argmax(np.abs(norms - 1.0)))
        raise ValueError(f"{name}: quaternion {i} has norm {norms[i]:.6f}, expected 1")


def validate_timestamps(t: np.ndarray, name: str = "timestamps_ns") -> None:
    """Raise ValueError unless ``t`` is a 1-D int64 array of strictly increasing stamps."""
    if t.ndim != 1:
        raise ValueError(f"{name}: expected shape (T,), got {t.shape}")
    if t.dtype != np.int64:
        raise ValueError(f"{name}: expected int64 nanoseconds, got {t.dtype}")
    if t.shape[0] > 1:
        d = np.diff(t)
        if np.any(d <= 0):
            i = int(np.flatnonzero(d <= 0)[0])
            raise ValueError(f"{name}: not strictly increasing at index {i + 1} "
                             f"({t[i]} -> {t[i + 1]})")


@dataclass
class CpfTrajectory:
    """World poses of the CPF over time plus the floor height (all SI, world z up)."""

    timestamps_ns: np.ndarray  # (T,) int64, device time
    T_world_cpf: np.ndarray  # (T, 7) float64, wxyz_xyz
    floor_z: float  # world z of the floor, metres

    def __post_init__(self) -> None:
        self.timestamps_ns = np.asarray(self.timestamps_ns)
        if self.timestamps_ns.dtype.kind in "iu":
            self.timestamps_ns = self.timestamps_ns.astype(np.int64, copy=False)
        self.T_world_cpf = np.asarray(self.T_world_cpf, dtype=np.float64)
        self.floor_z = float(self.floor_z)
        self.validate()

    def validate(self) -> None:
        """Raise ValueError with a clear message if any field is malformed."""
        validate_timestamps(self.timestamps_ns)
        validate_poses(self.T_world_cpf, "T_world_cpf")
        if self.T_world_cpf.shape[0] != self.timestamps_ns.shape[0]:
            raise ValueError(f"T_world_cpf has {self.T_world_cpf.shape[0]} poses but "
                             f"timestamps_ns has {self.timestamps_ns.shape[0]} stamps")
        if self.timestamps_ns.shape[0] == 0:
            raise ValueError("empty trajectory")
        if not np.isfinite(self.floor_z):
            raise ValueError(f"floor_z must be finite, got {self.floor_z}")

    def __len__(self) -> int:
        return int(self.timestamps_ns.shape[0])

    @property
    def duration_s(self) -> float:
        """Seconds between the first and last pose."""
        return float(self.timestamps_ns[-1] - self.timestamps_ns[0]) * 1e-9

    @property
    def rate_hz(self) -> float:
        """Mean pose rate (intervals / duration); 0 for a single pose."""
        d = self.duration_s
        return (len(self) - 1) / d if d > 0 else 0.0

    def path_length_m(self) -> float:
        """Length of the polyline through the CPF positions, metres."""
        return float(np.linalg.norm(np.diff(self.T_world_cpf[:, 4:], axis=0), axis=1).sum())

    def save(self, path: Path | str) -> Path:
        """Write an npz with keys ``timestamps_ns``, ``Ts_world_cpf``, ``floor_z``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:  # a file object: np.savez would append '.npz' to a name
            np.savez(f, timestamps_ns=self.timestamps_ns, Ts_world_cpf=self.T_world_cpf,
                     floor_z=np.float64(self.floor_z))
        return path

    @classmethod
    def load(cls, path: Path | str) -> "CpfTrajectory":
        """Read an npz written by :meth:`save` (validated; clear errors on missing keys)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"trajectory file not found: {path}")
        try:  # a damaged zip fails in zipfile, zlib or numpy, with their own types
            with np.load(path, allow_pickle=False) as data:
                files = sorted(data.files)
                arrays = {k: data[k] for k in NPZ_KEYS if k in files}
        except (ValueError, OSError, EOFError, NotImplementedError, zipfile.BadZipFile,
                zlib.error) as exc:
            raise ValueError(f"{path}: not a readable npz file ({type(exc).__name__}: "
                             f"{exc})") from None
        missing = [k for k in NPZ_KEYS if k not in arrays]
        if missing:
            raise ValueError(f"{path}: missing keys {missing} (has {files})")
        floor = np.asarray(arrays["floor_z"])
        if floor.size != 1:
            raise ValueError(f"{path}: floor_z must be a scalar, got shape {floor.shape}")
        try:
            return cls(arrays["timestamps_ns"], arrays["Ts_world_cpf"], float(floor))
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: {e}") from None
