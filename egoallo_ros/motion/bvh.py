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
BVH (Biovision Hierarchy) reader with vectorized forward kinematics.

Why not a PyPI library: `bvh` (0.3, 2017) is unmaintained and parses values one by one;
`bvhio` (maintained) builds a per-frame object hierarchy on PyGLM, which is slow for the
~350k frames of the training set and reports no line numbers. This reader parses the
hierarchy by tokens (keeping line numbers for errors), reads the motion block with numpy,
and runs FK over all frames at once.

Conventions: rotations compose in the order the channels are listed (``Zrotation Xrotation
Yrotation`` gives ``R = Rz @ Rx @ Ry``, column vectors); a joint's position channels, when
present, replace its OFFSET as the translation in the parent frame. Units and the up axis are
whatever the file used: BVH does not record them, so callers pass them explicitly to
`BvhClip.world` (e.g. ``scale=0.01`` for centimetres, ``up="y"``).
"""

from __future__ import annotations

from dataclasses import dataclass
import gzip
from pathlib import Path

import numpy as np

_ROT = {"xrotation": 0, "yrotation": 1, "zrotation": 2}
_POS = {"xposition": 0, "yposition": 1, "zposition": 2}

#: Rotation taking a Y-up frame (right-handed) to a Z-up one: (x, y, z) -> (x, -z, y).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class BvhSkeleton:
    """Joint hierarchy of a BVH file (End Sites are kept as `end_offsets`, not joints)."""

    names: tuple[str, ...]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3) OFFSET in the parent frame, file units
    channels: tuple[tuple[str, ...], ...]  # per joint, lower-case channel names
    end_offsets: dict[int, np.ndarray]  # joint index -> End Site OFFSET (3,)

    @property
    def num_joints(self) -> int:
        """Number of joints (End Sites excluded)."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Index of a joint by name (ValueError if absent)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"joint {name!r} not in skeleton {self.names}") from None

    def children(self, j: int) -> list[int]:
        """Child joint indices of joint j."""
        return [int(c) for c in np.nonzero(self.parents == j)[0]]


@dataclass(frozen=True)
class BvhClip:
    """A parsed BVH file: skeleton plus per-frame channel values."""

    path: str
    skeleton: BvhSkeleton
    frame_time: float  # seconds
    motion: np.ndarray  # (T, C) float64, channel values in file order

    @property
    def num_frames(self) -> int:
        """Number of motion frames."""
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        """Frame rate in Hz."""
        return 1.0 / self.frame_time

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotations (T, J, 3, 3) and translations (T, J, 3), file units."""
        sk = self.skeleton
        T, J = self.num_frames, sk.num_joints
        rots = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
        trans = np.broadcast_to(sk.offsets, (T, J, 3)).copy()
        col = 0
        for j, chans in enumerate(sk.channels):
            for ch in chans:
                vals = self.motion[:, col]
                col += 1
                if ch in _POS:
                    trans[:, j, _POS[ch]] = vals
                else:
                    rots[:, j] = rots[:, j] @ _axis_rotation(_ROT[ch], np.deg2rad(vals))
        return rots, trans

    def fk(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint rotations (T, J, 3, 3) and positions (T, J, 3) in file axes and units."""
        rots, trans = self.local_transforms()
        parents = self.skeleton.parents
        R = np.empty_like(rots)
        p = np.empty_like(trans)
        for j, par in enumerate(parents):
            if par < 0:
                R[:, j] = rots[:, j]
                p[:, j] = trans[:, j]
            else:
                if par >= j:
                    raise ValueError(f"{self.path}: joint order is not topological")
                R[:, j] = R[:, par] @ rots[:, j]
                p[:, j] = p[:, par] + np.einsum("tab,tb->ta", R[:, par], trans[:, j])
        return R, p

    def world(self, scale: float, up: str = "y") -> tuple[np.ndarray, np.ndarray]:
        """
        World rotations (T, J, 3, 3) and positions (T, J, 3) in a Z-up world, metres.

        `scale` converts file units to metres (0.01 for cm); `up` names the file's up axis
        ("y" or "z"). A joint's world rotation maps its local (file) frame into the Z-up world.
        """
        R, p = self.fk()
        if up.lower() == "y":
            C = Y_UP_TO_Z_UP
        elif up.lower() == "z":
            C = np.eye(3)
        else:
            raise ValueError(f"unsupported up axis {up!r} (use 'y' or 'z')")
        return np.einsum("ab,tjbc->tjac", C, R), scale * np.einsum("ab,tjb->tja", C, p)


def _axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about a coordinate axis by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i, k = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., k, k] = c
    out[..., i, k] = -s
    out[..., k, i] = s
    return out


def _read_text(path: Path) -> str:
    """Read a .bvh or .bvh.gz file as text."""
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8", errors="replace") as f:
                return f.read()
        return path.read_text(encoding="utf-8", errors="replace")
    except (OSError, EOFError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path}: cannot read ({exc})") from exc


class _Tokens:
    """Whitespace tokens with their 1-based line numbers, for error messages."""

    def __init__(self, path: str, lines: list[str]) -> None:
        self.path = path
        self.toks: list[tuple[str, int]] = []
        for n, line in enumerate(lines, start=1):
            self.toks.extend((t, n) for t in line.split())
        self.i = 0
        self.last_line = len(lines)

    def error(self, msg: str, line: int | None = None) -> ValueError:
        if line is None:
            line = self.toks[self.i][1] if self.i < len(self.toks) else self.last_line
        return ValueError(f"{self.path}, line {line}: {msg}")

    def take(self, what: str) -> tuple[str, int]:
        if self.i >= len(self.toks):
            raise self.error(f"unexpected end of file, expected {what}")
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.take(repr(word))
        if tok.upper() != word.upper():
            raise self.error(f"expected {word!r}, got {tok!r}", line)
        return line

    def floats(self, n: int, what: str) -> np.ndarray:
        out = []
        for _ in range(n):
            tok, line = self.take(what)
            try:
                out.append(float(tok))
            except ValueError:
                raise self.error(f"expected a number for {what}, got {tok!r}", line) from None
        return np.array(out)


def _parse_hierarchy(tk: _Tokens) -> BvhSkeleton:
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_offsets: dict[int, np.ndarray] = {}
    tk.expect("HIERARCHY")
    word, line = tk.take("ROOT")
    if word.upper() != "ROOT":
        raise tk.error(f"expected 'ROOT', got {word!r}", line)

    def joint(parent: int) -> None:
        name, _ = tk.take("joint name")
        idx = len(names)
        names.append(name)
        parents.append(parent)
        channels.append(())
        tk.expect("{")
        tk.expect("OFFSET")
        offsets.append(tk.floats(3, f"OFFSET of {name}"))
        while True:
            word, line = tk.take("CHANNELS, JOINT, End Site or '}'")
            up = word.upper()
            if up == "CHANNELS":
                n_tok, n_line = tk.take("channel count")
                try:
                    n = int(n_tok)
                except ValueError:
                    raise tk.error(f"bad channel count {n_tok!r}", n_line) from None
                got = []
                for _ in range(n):
                    ch, ch_line = tk.take("channel name")
                    if ch.lower() not in _ROT and ch.lower() not in _POS:
                        raise tk.error(f"unknown channel {ch!r}", ch_line)
                    got.append(ch.lower())
                channels[idx] = tuple(got)
            elif up == "JOINT":
                joint(idx)
            elif up == "END":
                tk.expect("Site")
                tk.expect("{")
                tk.expect("OFFSET")
                end_offsets[idx] = tk.floats(3, f"End Site OFFSET of {name}")
                tk.expect("}")
            elif up == "}":
                return
            else:
                raise tk.error(f"unexpected token {word!r} in joint {name}", line)

    joint(-1)
    return BvhSkeleton(
        names=tuple(names),
        parents=np.array(parents, dtype=np.int64),
        offsets=np.stack(offsets),
        channels=tuple(channels),
        end_offsets=end_offsets,
    )


def parse_bvh(text: str, path: str = "<string>") -> BvhClip:
    """Parse BVH text; raises ValueError naming `path` and the offending line."""
    lines = text.splitlines()
    try:
        motion_line = next(i for i, s in enumerate(lines) if s.strip().upper() == "MOTION")
    except StopIteration:
        raise ValueError(f"{path}, line {len(lines)}: no MOTION section") from None
    tk = _Tokens(path, lines[:motion_line])
    skeleton = _parse_hierarchy(tk)
    if tk.i != len(tk.toks):
        raise tk.error(f"unexpected token {tk.toks[tk.i][0]!r} after the hierarchy")
    n_chan = sum(len(c) for c in skeleton.channels)

    def header(k: int, key: str) -> tuple[str, int]:
        ln = motion_line + 1 + k
        if ln >= len(lines):
            raise ValueError(f"{path}, line {ln + 1}: unexpected end of file, expected {key!r}")
        s = lines[ln].strip()
        if not s.lower().startswith(key.lower()):
            raise ValueError(f"{path}, line {ln + 1}: expected {key!r}, got {s[:40]!r}")
        return s[len(key):].strip(), ln + 1

    frames_s, fl = header(0, "Frames:")
    ftime_s, tl = header(1, "Frame Time:")
    try:
        n_frames = int(frames_s)
    except ValueError:
        raise ValueError(f"{path}, line {fl}: bad frame count {frames_s!r}") from None
    try:
        frame_time = float(ftime_s)
    except ValueError:
        raise ValueError(f"{path}, line {tl}: bad frame time {ftime_s!r}") from None
    if n_frames < 0 or not frame_time > 0:
        raise ValueError(f"{path}, line {fl}: frames {n_frames}, frame time {frame_time}")
    first = motion_line + 3
    data_lines = lines[first:]
    # Drop trailing blank lines only; a blank line in the middle is a format error below.
    while data_lines and not data_lines[-1].strip():
        data_lines.pop()
    if len(data_lines) < n_frames:
        raise ValueError(
            f"{path}, line {first + len(data_lines)}: truncated motion: header says "
            f"{n_frames} frames, file has {len(data_lines)}")
    if len(data_lines) > n_frames:
        raise ValueError(
            f"{path}, line {first + n_frames + 1}: {len(data_lines) - n_frames} lines after "
            f"the {n_frames} frames the header announces")
    motion = np.empty((n_frames, n_chan))
    try:
        block = np.array(" ".join(data_lines).split(), dtype=np.float64)
        ok = block.size == n_frames * n_chan
    except ValueError:
        ok = False
    if ok:
        motion[:] = block.reshape(n_frames, n_chan)
    else:  # find the first bad line for the message
        for k, s in enumerate(data_lines):
            parts = s.split()
            if len(parts) != n_chan:
                raise ValueError(
                    f"{path}, line {first + k + 1}: expected {n_chan} values, got {len(parts)}")
            try:
                motion[k] = np.array(parts, dtype=np.float64)
            except ValueError:
                raise ValueError(f"{path}, line {first + k + 1}: non-numeric value") from None
    if not np.all(np.isfinite(motion)):
        k = int(np.nonzero(~np.all(np.isfinite(motion), axis=1))[0][0])
        raise ValueError(f"{path}, line {first + k + 1}: non-finite value")
    return BvhClip(path=path, skeleton=skeleton, frame_time=frame_time, motion=motion)


def read_bvh(path: str | Path) -> BvhClip:
    """Read a `.bvh` or `.bvh.gz` file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    return parse_bvh(_read_text(path), str(path))


def matrix_to_euler(R: np.ndarray, order: str) -> np.ndarray:
    """
    Angles (..., 3) in radians with R = R_a(α) R_b(β) R_c(γ) for `order` "abc" (e.g. "zxy").

    The inverse of the reader's composition; three distinct axes (Tait-Bryan). At the gimbal
    singularity (β = ±90°) γ is set to zero and α takes the whole rotation.
    """
    i, j, k = ("xyz".index(c) for c in order.lower())
    if len({i, j, k}) != 3:
        raise ValueError(f"rotation order {order!r} needs three distinct axes")
    sign = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    sb = np.clip(sign * R[..., i, k], -1.0, 1.0)
    beta = np.arcsin(sb)
    alpha = np.arctan2(-sign * R[..., j, k], R[..., k, k])
    gamma = np.arctan2(-sign * R[..., i, j], R[..., i, i])
    lock = np.abs(sb) > 1.0 - 1e-9
    if np.any(lock):
        alpha = np.where(lock, np.arctan2(sign * R[..., k, j], R[..., j, j]), alpha)
        gamma = np.where(lock, 0.0, gamma)
    return np.stack([alpha, beta, gamma], axis=-1)


def format_bvh(skeleton: BvhSkeleton, local_rots: np.ndarray, root_pos: np.ndarray,
               frame_time: float) -> str:
    """
    BVH text of a motion: local rotations (T, J, 3, 3) and root translations (T, 3).

    Channels follow `skeleton.channels` (rotations in their listed order; a non-root joint's
    position channels carry its OFFSET); angles in degrees, file units as given. Joints are
    written depth first, so a reader's joint order is that of the file, not `skeleton`'s.
    """
    sk = skeleton
    T = local_rots.shape[0]
    lines = ["HIERARCHY"]
    order: list[int] = []

    def joint(j: int, depth: int) -> None:
        order.append(j)
        pad = "  " * depth
        kind = "ROOT" if sk.parents[j] < 0 else "JOINT"
        lines.append(f"{pad}{kind} {sk.names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET " + " ".join(f"{v:.6f}" for v in sk.offsets[j]))
        chans = [c[0].upper() + c[1:] for c in sk.channels[j]]
        lines.append(f"{pad}  CHANNELS {len(chans)} " + " ".join(chans))
        for c in sk.children(j):
            joint(c, depth + 1)
        if j in sk.end_offsets:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET " + " ".join(f"{v:.6f}" for v in sk.end_offsets[j]))
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    joint(int(np.nonzero(sk.parents < 0)[0][0]), 0)
    cols = []
    for j in order:
        chans = sk.channels[j]
        rot = "".join(c[0] for c in chans if c in _ROT)
        angles = np.degrees(matrix_to_euler(local_rots[:, j], rot)) if rot else None
        r = 0
        for c in chans:
            if c in _POS:
                pos = root_pos if sk.parents[j] < 0 else np.broadcast_to(sk.offsets[j], (T, 3))
                cols.append(pos[:, _POS[c]])
            else:
                assert angles is not None
                cols.append(angles[:, r])
                r += 1
    motion = np.stack(cols, axis=1) if cols else np.zeros((T, 0))
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {frame_time:.8f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    return "\n".join(lines) + "\n"


def write_bvh(path: str | Path, skeleton: BvhSkeleton, local_rots: np.ndarray,
              root_pos: np.ndarray, frame_time: float) -> Path:
    """Write `format_bvh`'s text to `path` (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_bvh(skeleton, local_rots, root_pos, frame_time), encoding="ascii")
    return path
