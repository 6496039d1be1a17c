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
Rig maps: how a mocap skeleton's joints map onto the body model, read from a small YAML file.

Why a file per rig: labs export their mocap from many tools (Bandai, CMU conversions, Mixamo,
Rokoko, Motive, MVN) and each names its joints its own way; the retargeting itself
(`motion.retarget`) is one method for all of them, so what differs per rig is data. The
built-in maps live in `assets/rigs/*.yaml`; `--rig FILE` takes a user's own. The format (read
with `yaml.safe_load` only, every key checked):

- ``name``: the rig's name; ``unit``: m, cm, mm, inch, cmu (the CMU ASF unit, 1/0.45 inch) or
  auto (the listed unit giving the most plausible leg length); ``up``: y or z (the file's up).
- ``joints``: body-model joint (SMPL-H name, `body.joints.BODY_JOINT_NAMES`) -> source joint,
  or a list of alternative source names (the first present in a file is used). Required:
  pelvis, hips, knees, ankles, spine3, head, shoulders, elbows, wrists; the others are
  optional (an unmapped spine joint or neck is interpolated, any other follows its parent).
- ``rest_pose``: zero (the file's zero-rotation pose is the rest pose, as in CMU and Mixamo
  exports) or vote (derived from the motion, for rigs whose zero pose is not a rest pose).
- ``rest_axes`` (optional hints): source joint -> where its local X, Y, Z point in the body
  model's rest frame (+Y up, +Z forward, +X the body's left), e.g. "+Y-X+Z".
- ``flat_foot_pitch_deg`` (optional): source foot joint -> its bone's pitch below horizontal
  when the foot stands flat (the foot is then aligned flat-to-flat).
- ``fit``: limbs (β from the long limb bones; joint placements differ between rigs) or all
  (every mapped bone: for skeletons that are the body model's own, such as an export).
- ``strip_namespace`` (optional, default false): match "ns:Hips" as "Hips" (Mixamo writes
  mixamorig:, mixamorig1:, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from egoallo_ros.body.joints import BODY_JOINT_NAMES
from egoallo_ros.motion.bvh import BvhSkeleton
from egoallo_ros.motion.retarget import axes_to_matrix, SourceRig
from egoallo_ros.motion.skeleton import SMPLH_PARENTS

RIG_DIR = Path(__file__).resolve().parents[1] / "assets" / "rigs"
#: Built-in rigs in detection order (a tie in mapped joints goes to the earlier one).
BUILTIN_RIGS: tuple[str, ...] = ("bandai", "cmu", "mixamo", "smpl")

UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254,
                           "cmu": 0.0254 / 0.45}
#: Typical adult hip-to-ankle length (m), for `unit: auto`.
TYPICAL_LEG_M = 0.85
REQUIRED: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "spine3", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist")
#: The body joint a joint's bone points to (52-index), along the limb or the spine.
CHAIN_CHILD: dict[int, int] = {3: 6, 6: 9, 9: 12, 12: 15, 1: 4, 2: 5, 4: 7, 5: 8, 7: 10,
                               8: 11, 13: 16, 14: 17, 16: 18, 17: 19, 18: 20, 19: 21}
_KEYS = {"name", "unit", "up", "joints", "rest_pose", "rest_axes", "flat_foot_pitch_deg",
         "fit", "strip_namespace"}


@dataclass(frozen=True)
class RigMap:
    """A rig file's content: target joint (52-index, body only) -> alternative source names."""

    name: str
    joints: dict[int, tuple[str, ...]]
    unit: str
    up: str
    rest_pose: str
    rest_axes: dict[str, str]
    flat_pitch: dict[str, float]
    fit: str
    strip_namespace: bool

    def _lookup(self, names: Sequence[str]) -> dict[str, str]:
        """Map of matchable name -> the file's name."""
        if not self.strip_namespace:
            return {n: n for n in names}
        return {n.rsplit(":", 1)[-1]: n for n in names}

    def match(self, names: Sequence[str]) -> tuple[dict[int, str], list[str]]:
        """Mapped target joints -> the file's joint names, and the required ones unmapped."""
        lookup = self._lookup(names)
        found: dict[int, str] = {}
        for k, alts in self.joints.items():
            for a in alts:
                if a in lookup:
                    found[k] = lookup[a]
                    break
        missing = [n for n in REQUIRED if BODY_JOINT_NAMES.index(n) not in found]
        return found, missing

    def resolve(self, skeleton: BvhSkeleton | None = None) -> SourceRig:
        """
        The retargeting description of this rig for one file's skeleton.

        Without a skeleton, each joint's first name is used and `unit: auto` is refused.
        ValueError names the required body joints that no source joint maps to.
        """
        names = skeleton.names if skeleton is not None else [a[0] for a in self.joints.values()]
        found, missing = self.match(names)
        if missing:
            where = skeleton.names if skeleton is not None else ()
            raise ValueError(
                f"rig {self.name!r}: no source joint for "
                + ", ".join(f"{m} ({'|'.join(self.joints.get(BODY_JOINT_NAMES.index(m), ()))})"
                            for m in missing)
                + (f"; the file has {', '.join(where)}" if where else ""))
        scale = self._scale(skeleton, found)
        rest_axes = {found_name: spec for found_name, spec in (
            (self._lookup(names).get(n), s) for n, s in self.rest_axes.items()) if found_name}
        flat = {f: p for f, p in ((self._lookup(names).get(n), p)
                                  for n, p in self.flat_pitch.items()) if f}
        return build_source_rig(self.name, found, scale, self.up, self.rest_pose, rest_axes,
                                flat, self.fit)

    def _scale(self, skeleton: BvhSkeleton | None, found: dict[int, str]) -> float:
        if self.unit != "auto":
            return UNITS[self.unit]
        if skeleton is None:
            raise ValueError(f"rig {self.name!r}: unit auto needs a file")
        legs = []
        for hip, ankle in ((1, 7), (2, 8)):
            j, a = skeleton.index(found[ankle]), skeleton.index(found[hip])
            length = 0.0
            while j != a and j >= 0:
                length += float(np.linalg.norm(skeleton.offsets[j]))
                j = int(skeleton.parents[j])
            legs.append(length)
        leg = float(np.mean(legs))
        if not leg > 0:
            raise ValueError(f"rig {self.name!r}: zero leg length, cannot guess the unit")
        return min(UNITS.values(), key=lambda s: abs(np.log(leg * s / TYPICAL_LEG_M)))


def build_source_rig(name: str, found: dict[int, str], scale: float, up: str, rest_pose: str,
                     rest_axes: dict[str, str], flat_pitch: dict[str, float],
                     fit: str) -> SourceRig:
    """
    Derive bones, leaves and comparison points from a target -> source joint map.

    A mapped joint's bone runs to the nearest mapped joint along `CHAIN_CHILD` (the pelvis's
    bone is the hip line, right to left); a mapped joint with none is a leaf that keeps its
    parent bone's rest swing (toes, hands), except the head, whose frame stays level.
    """
    orient = {k: found[k] for k in sorted(found)}
    bones: dict[str, tuple[tuple[str, str], tuple[int, int]]] = {
        found[0]: ((found[2], found[1]), (2, 1))}
    leaves: dict[str, str | None] = {}
    for k in sorted(found):
        if k == 0:
            continue
        b = CHAIN_CHILD.get(k)
        while b is not None and b not in found:
            b = CHAIN_CHILD.get(b)
        if b is not None:
            bones[found[k]] = ((found[k], found[b]), (k, b))
        elif k == 15:
            leaves[found[k]] = None
        else:
            a = _parent_of(k)
            while a not in found:
                a = _parent_of(a)
            leaves[found[k]] = found[a]
    points = tuple((k, found[k]) for k in sorted(found) if k != 0)
    return SourceRig(orient, bones, leaves, points, found[1], found[2], (3, 6, 9),
                     rest_axes or None, flat_pitch or None, name=name, scale=scale, up=up,
                     rest_pose=rest_pose, fit=fit)


def _parent_of(k: int) -> int:
    return int(SMPLH_PARENTS[k])


def parse_rig(data: Any, origin: str) -> RigMap:
    """Validate a loaded YAML document; ValueError naming `origin` and the bad key."""
    def bad(msg: str) -> ValueError:
        return ValueError(f"{origin}: {msg}")

    if not isinstance(data, dict):
        raise bad("a rig file is a mapping (name, unit, up, joints, ...)")
    unknown = set(data) - _KEYS
    if unknown:
        raise bad(f"unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise bad("'name' must be a non-empty string")
    unit = data.get("unit", "m")
    if unit not in UNITS and unit != "auto":
        raise bad(f"'unit' must be one of {', '.join(UNITS)}, auto; got {unit!r}")
    up = data.get("up", "y")
    if up not in ("y", "z"):
        raise bad(f"'up' must be y or z, got {up!r}")
    rest_pose = data.get("rest_pose", "zero")
    if rest_pose not in ("zero", "vote"):
        raise bad(f"'rest_pose' must be zero or vote, got {rest_pose!r}")
    fit = data.get("fit", "limbs")
    if fit not in ("limbs", "all"):
        raise bad(f"'fit' must be limbs or all, got {fit!r}")
    strip = data.get("strip_namespace", False)
    if not isinstance(strip, bool):
        raise bad("'strip_namespace' must be true or false")
    raw = data.get("joints")
    if not isinstance(raw, dict) or not raw:
        raise bad("'joints' must map body-model joints to source joints")
    joints: dict[int, tuple[str, ...]] = {}
    for target, src in raw.items():
        if target not in BODY_JOINT_NAMES:
            raise bad(f"'joints': {target!r} is not a body joint "
                      f"({', '.join(BODY_JOINT_NAMES)})")
        alts = [src] if isinstance(src, str) else src
        if not isinstance(alts, list) or not alts or not all(
                isinstance(a, str) and a for a in alts):
            raise bad(f"'joints': {target} must be a source joint name or a list of them")
        joints[BODY_JOINT_NAMES.index(target)] = tuple(alts)
    for req in ("pelvis", "left_hip", "right_hip"):
        if BODY_JOINT_NAMES.index(req) not in joints:
            raise bad(f"'joints' must map {req}")
    rest_axes = data.get("rest_axes") or {}
    if not isinstance(rest_axes, dict):
        raise bad("'rest_axes' must map source joints to axes like \"+Y-X+Z\"")
    for j, spec in rest_axes.items():
        try:
            axes_to_matrix(str(spec))
        except ValueError as exc:
            raise bad(f"'rest_axes': {j}: {exc}") from None
    flat = data.get("flat_foot_pitch_deg") or {}
    if not isinstance(flat, dict) or not all(
            isinstance(v, (int, float)) and -90 < v < 90 for v in flat.values()):
        raise bad("'flat_foot_pitch_deg' must map source feet to degrees in (-90, 90)")
    return RigMap(name, joints, unit, up, rest_pose, {str(k): str(v) for k, v in
                                                      rest_axes.items()},
                  {str(k): float(v) for k, v in flat.items()}, fit, strip)


@lru_cache(maxsize=None)
def load_rig(name_or_file: str) -> RigMap:
    """A built-in rig by name, or a rig YAML file by path."""
    path = RIG_DIR / f"{name_or_file}.yaml" if name_or_file in BUILTIN_RIGS else Path(
        name_or_file)
    if not path.is_file():
        raise FileNotFoundError(
            f"{name_or_file}: no such rig file (built-in rigs: {', '.join(BUILTIN_RIGS)})")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None
    return parse_rig(data, str(path))


def detect_rig(skeleton: BvhSkeleton, candidates: Sequence[RigMap]) -> RigMap:
    """
    The candidate that maps every required joint of `skeleton`, mapping the most joints.

    ValueError, naming the closest candidate's unmapped joints, when none fits.
    """
    best: tuple[int, int, RigMap] | None = None
    closest: tuple[int, RigMap, list[str]] | None = None
    for i, rig in enumerate(candidates):
        found, missing = rig.match(skeleton.names)
        if not missing and (best is None or len(found) > best[0]):
            best = (len(found), -i, rig)
        if closest is None or len(missing) < len(closest[2]):
            closest = (i, rig, missing)
    if best is not None:
        return best[2]
    assert closest is not None, "no candidate rigs"
    _, rig, missing = closest
    raise ValueError(
        f"no rig maps these joints (closest: {rig.name!r}, which lacks "
        + ", ".join(f"{m} ({'|'.join(rig.joints.get(BODY_JOINT_NAMES.index(m), ()))})"
                    for m in missing)
        + f"); the file has {', '.join(skeleton.names)}; write a rig file (see README) "
        "and pass --rig FILE")


def rigs_from_args(specs: Sequence[str] | None) -> list[RigMap]:
    """`--rig` values (names or files) to rig maps; none given: every built-in rig."""
    return [load_rig(s) for s in (specs or BUILTIN_RIGS)]
