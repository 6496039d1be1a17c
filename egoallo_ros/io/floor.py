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
Floor height from the MPS semidense point cloud, as the EgoAllo reference estimates it.

Reference: ``egoallo/data/aria_mps.load_point_cloud_and_find_ground`` (spec §7). The behaviour is
kept on purpose, quirks included, so floor heights match the reference's:

* only the strictly filtered points (inverse-depth std < 1e-4, depth std < 5e-3) are fitted;
* the sorted z values are trimmed with ``zs[n // 10000: -n // 10000]``, where Python precedence
  makes the end ``floor(-n / 10000)``: for n < 10000 only the last value is dropped;
* candidates are the bottom α of the z *range* (α = 0.1 below 10,000 points, else 0.15);
* 10,000 random candidates, inliers ``|z - c| < 0.01``, the first best count wins;
* a winner with ≤ 3 points of the full filtered set within 0.075 m is noise: its 0.01 m
  neighbourhood is removed and the fit restarts;
* the floor is the median of the candidate z within 0.01 m of the winner.

The reference draws from the global numpy RNG; here the generator is seeded, so results are
deterministic. One deliberate, switchable departure: :func:`fit_floor` falls back to the
reference's "less filtered" set when the strict set is too small (see there).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: (inverse-distance std, distance std) thresholds of the reference's two confidence filters.
FILTERED_THRESHOLDS: tuple[float, float] = (1e-4, 5e-3)  # used for the floor fit
LESS_FILTERED_THRESHOLDS: tuple[float, float] = (1e-3, 0.05)  # for visualization

_POINT_COLUMNS = ("px_world", "py_world", "pz_world", "inv_dist_std", "dist_std")


@dataclass(frozen=True)
class PointCloud:
    """MPS semidense points in the world frame with their per-point uncertainty."""

    positions: np.ndarray  # (N, 3) float64, metres, world frame
    inv_dist_std: np.ndarray  # (N,) float64
    dist_std: np.ndarray  # (N,) float64

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def select(self, mask: np.ndarray) -> "PointCloud":
        """Return the points where ``mask`` is true."""
        return PointCloud(self.positions[mask], self.inv_dist_std[mask], self.dist_std[mask])


def find_points_file(slam_dir: Path | str) -> Path:
    """Pick the reference's point file: ``semidense_points`` first, else ``global_points``."""
    slam_dir = Path(slam_dir)
    for name in ("semidense_points.csv.gz", "global_points.csv.gz"):
        if (slam_dir / name).is_file():
            return slam_dir / name
    raise FileNotFoundError(
        f"no semidense_points.csv.gz or global_points.csv.gz in {slam_dir}")


def read_points(path: Path | str) -> PointCloud:
    """
    Read an MPS ``global_points.csv.gz`` / ``semidense_points.csv.gz`` file.

    Parsed with pandas rather than projectaria_tools, so the floor fit needs no Aria SDK; the
    columns are those of the MPS point-cloud format.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud file not found: {path}")
    df = pd.read_csv(path, usecols=lambda c: c in _POINT_COLUMNS)
    missing = [c for c in _POINT_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; is this an MPS point cloud?")
    pos = df[["px_world", "py_world", "pz_world"]].to_numpy(dtype=np.float64)
    return PointCloud(pos, df["inv_dist_std"].to_numpy(np.float64),
                      df["dist_std"].to_numpy(np.float64))


def filter_points_from_confidence(points: PointCloud,
                                  threshold_invdep: float = FILTERED_THRESHOLDS[0],
                                  threshold_dep: float = FILTERED_THRESHOLDS[1]) -> PointCloud:
    """
    Keep points with ``inv_dist_std < threshold_invdep`` and ``dist_std < threshold_dep``.

    Same rule as ``projectaria_tools.core.mps.utils.filter_points_from_confidence``.
    """
    mask = (points.inv_dist_std < threshold_invdep) & (points.dist_std < threshold_dep)
    return points.select(mask)


def _first_best_candidate(kept: np.ndarray, draws: np.ndarray, tol: float) -> float:
    """
    Return the first drawn candidate with the most inliers (``|kept - c| < tol``).

    Equivalent to the reference's loop with a strict ``>`` update, evaluated once per distinct
    candidate value instead of once per draw.
    """
    values, inverse = np.unique(draws, return_inverse=True)
    counts = np.empty(values.shape[0], dtype=np.int64)
    chunk = max(1, 4_000_000 // max(1, kept.shape[0]))
    for i in range(0, values.shape[0], chunk):
        v = values[i:i + chunk]
        counts[i:i + chunk] = (np.abs(kept[None, :] - v[:, None]) < tol).sum(axis=1)
    first = int(np.argmax(counts[inverse]))  # argmax returns the first maximum
    return float(draws[first])


def ransac_floor_z(z: np.ndarray, seed: int = 0, iterations: int = 10_000,
                   inlier_tol: float = 0.01, noise_radius: float = 0.075,
                   min_support: int = 3) -> float:
    """
    Estimate the floor height from filtered point heights with the reference's 1-D RANSAC.

    ``z`` are the world heights (metres) of the confidence-filtered points; ``seed`` seeds the
    numpy Generator that draws the ``iterations`` candidates (the reference is unseeded);
    inliers are ``|z - c| < inlier_tol``; a winner with at most ``min_support`` points of the
    full set within ``noise_radius`` is noise. Returns the floor height in metres.
    """
    return _ransac(z, seed, iterations, inlier_tol, noise_radius, min_support)[0]


def _ransac(z: np.ndarray, seed: int, iterations: int, inlier_tol: float,
            noise_radius: float, min_support: int) -> tuple[float, int]:
    """Run the §7 RANSAC; return (floor z, number of noise-cluster retries)."""
    z_all = np.asarray(z, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(z_all)):
        raise ValueError("point heights contain NaN or inf")
    rng = np.random.default_rng(seed)
    retries = 0
    while True:
        n = z_all.shape[0]
        zs = np.sort(z_all)[n // 10000: -n // 10000]  # sic: end is floor(-n / 10000)
        if zs.shape[0] == 0:
            raise ValueError(f"too few points for the floor fit ({n} left after {retries} "
                             "noise-cluster removals)")
        alpha = 0.1 if n < 10000 else 0.15
        lo, hi = zs[0], zs[-1]
        kept = zs[zs <= lo + alpha * (hi - lo)]
        draws = kept[rng.integers(0, kept.shape[0], size=iterations)]
        best_z = _first_best_candidate(kept, draws, inlier_tol)
        if np.count_nonzero(np.abs(z_all - best_z) < noise_radius) <= min_support:
            z_all = z_all[~(np.abs(z_all - best_z) < inlier_tol)]
            retries += 1
            continue
        return float(np.median(kept[np.abs(kept - best_z) < inlier_tol])), retries


@dataclass(frozen=True)
class FloorFit:
    """A floor estimate and how it was obtained (for logs and bag metadata)."""

    floor_z: float  # metres, world z
    thresholds: tuple[float, float]  # confidence filter actually used
    num_points: int  # points that passed it
    noise_retries: int  # noise clusters removed before the accepted fit
    fallback: bool  # True if the strict filter kept too few points


def fit_floor(points: PointCloud | Path | str, seed: int = 0,
              thresholds: tuple[float, float] = FILTERED_THRESHOLDS,
              min_points: int = 1000,
              fallback_thresholds: tuple[float, float] | None = LESS_FILTERED_THRESHOLDS,
              ) -> FloorFit:
    """
    Filter the points by confidence and fit the floor height with :func:`ransac_floor_z`.

    The reference always fits the strict set. On a sparse cloud that set can be tiny (the
    Aria sample's ``global_points.csv.gz``: 72 of 99,472 points) and the noise-cluster retry then
    climbs to furniture (-0.24 m there, 0.23 m under the head). So if fewer than ``min_points``
    pass ``thresholds``, the ``fallback_thresholds`` set (the reference's "less filtered" one) is
    fitted instead. ``min_points=0`` or ``fallback_thresholds=None`` is the reference exactly.
    """
    if not isinstance(points, PointCloud):
        points = read_points(points)
    used = thresholds
    filtered = filter_points_from_confidence(points, *thresholds)
    fallback = False
    if len(filtered) < min_points and fallback_thresholds is not None:
        used = fallback_thresholds
        filtered = filter_points_from_confidence(points, *fallback_thresholds)
        fallback = True
    if len(filtered) == 0:
        raise ValueError(f"no points pass the confidence filter {used} (of {len(points)}): "
                         "cannot estimate the floor")
    z, retries = _ransac(filtered.positions[:, 2], seed, 10_000, 0.01, 0.075, 3)
    return FloorFit(z, used, len(filtered), retries, fallback)


def estimate_floor_z(points: PointCloud | Path | str, seed: int = 0,
                     min_points: int = 1000) -> float:
    """Return the floor height (metres) of :func:`fit_floor` with its defaults."""
    return fit_floor(points, seed=seed, min_points=min_points).floor_z
