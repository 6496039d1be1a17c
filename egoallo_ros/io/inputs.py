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

"""One entry point for every input the offline jobs accept, each turned into a CpfTrajectory."""

from __future__ import annotations

from pathlib import Path

from egoallo_ros.io.trajectory import CpfTrajectory


def load_trajectory(path: str | Path, vrs: str | Path | None = None) -> CpfTrajectory:
    """A CPF trajectory at ~30 Hz from an MPS CSV, a trajectory npz, or a ROS 2 bag.

    - `closed_loop_trajectory.csv` (MPS): ~1 kHz device poses subsampled to 30 Hz, composed with
      `T_device_cpf` from the factory calibration in `vrs`; the floor from the point cloud
      beside it.
    - `.npz`: `Ts_world_cpf`, `timestamps_ns`, `floor_z` (as `egoallo cpf-from-bvh` writes).
    - a bag folder or `.mcap`/`.db3` file: the CPF pose topic (see `egoallo_ros.io.bags`).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    if path.suffix == ".csv":
        from egoallo_ros.io.aria import (
            load_cpf_trajectory,
            load_device_calibration,
            T_device_cpf_from_calibration,
        )

        if vrs is None:
            raise ValueError(f"{path}: an MPS trajectory needs --vrs (a VRS recording of the same "
                             "glasses) for the device → CPF transform")
        T_device_cpf = T_device_cpf_from_calibration(load_device_calibration(vrs))
        return load_cpf_trajectory(path.parent, T_device_cpf)
    if path.suffix == ".npz":
        return CpfTrajectory.load(path)
    if path.is_dir() or path.suffix in (".mcap", ".db3"):
        from egoallo_ros.io.bags import read_cpf_trajectory

        return read_cpf_trajectory(path)
    raise ValueError(f"{path}: expected an MPS .csv, a trajectory .npz or a ROS 2 bag")
