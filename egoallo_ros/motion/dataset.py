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
The training-set file (HDF5): writing it from BVH clips, and reading random windows.

Layout (format version 1). M sequences (each clip, and its mirror image), N frames in all,
S shape variants per sequence (variant 0: β fitted to the source actor; 1..S-1: sampled):

- ``seq/name`` (M,) str, ``seq/clip`` (M,) str (the source file; mirror shares it),
  ``seq/content`` (M,) str, ``seq/mirrored`` (M,) bool, ``seq/split`` (M,) uint8
  (0 train, 1 val; by clip), ``seq/start`` (M,) int64 and ``seq/length`` (M,) int64 (frame
  range in ``frames/*``), ``seq/betas`` (M, S, 16), ``seq/height`` (M, S), ``seq/floor_z``
  (M, S) (what was subtracted from the retargeted z).
- ``frames/body_quats`` (N, 21, 4), ``frames/hand_quats`` (N, 30, 4): shared by the shape
  variants (the same joint rotations on every body).
- ``frames/T_world_root``, ``frames/T_world_cpf``, ``frames/T_cpf_tm1_cpf_t`` (S, N, 7) and
  ``frames/contacts`` (S, N, 21) uint8: per shape variant.

All floats are float32, chunked along frames (random windows read a few chunks), 30 fps,
raw frame 0 of every sequence dropped (§3.3). Attributes record the seed, sources, counts
and the data licence.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
import json
import multiprocessing
import os
from pathlib import Path
import re
from typing import Any, Callable, Iterator, Sequence

import h5py
import numpy as np

from egoallo_ros.geometry.numpy_se3 import quat_slerp, se3_relative
from egoallo_ros.motion.amass import amass_sequence, read_amass
from egoallo_ros.motion.bvh import BvhClip, read_bvh
from egoallo_ros.motion.retarget import Retargeted, Retargeter, SourceRig
from egoallo_ros.motion.rig import detect_rig, RigMap, rigs_from_args
from egoallo_ros.motion.sequence import mirror, PosedSequence, training_arrays
from egoallo_ros.motion.shape import fit_betas, height_gradient, sample_betas, scale_trajectory
from egoallo_ros.motion.skeleton import skeleton_from_model, TargetSkeleton

FORMAT_VERSION = 1
CHUNK = 64
PER_VARIANT = ("T_world_root", "T_world_cpf", "T_cpf_tm1_cpf_t", "contacts")
SHARED = ("body_quats", "hand_quats")
FIELD_SHAPES = {"T_world_root": (7,), "T_world_cpf": (7,), "T_cpf_tm1_cpf_t": (7,),
                "contacts": (21,), "body_quats": (21, 4), "hand_quats": (30, 4)}
BANDAI_LICENSE = ("Bandai-Namco-Research-Motiondataset, Bandai Namco Research Inc., "
                  "CC BY-NC 4.0 (non-commercial; models trained on it inherit this)")
#: A β fit's cache key: (rig name, rounded skeleton offsets as bytes).
FitKey = tuple[str, bytes]


@dataclass
class SequenceRecord:
    """One stored sequence: shared rotations plus per-variant fields."""

    name: str
    clip: str
    content: str
    mirrored: bool
    shared: dict[str, np.ndarray]  # body_quats (T, 21, 4), hand_quats (T, 30, 4)
    variants: list[dict[str, np.ndarray]]  # per variant: PER_VARIANT fields
    betas: np.ndarray  # (S, 16)
    heights: np.ndarray  # (S,)
    floor_z: np.ndarray  # (S,)
    source: str = "amass"  # the rig map's name for BVH clips
    retarget_error_m: float = float("nan")  # mean joint distance after bone normalization

    @property
    def length(self) -> int:
        """Stored frames."""
        return int(self.shared["body_quats"].shape[0])


def clip_content(path: str | Path) -> str:
    """Content label: Bandai dataset-N_{content}_{style}_{id}.bvh.gz, else the parent folder."""
    stem = Path(path).name.split(".")[0]
    m = re.match(r"(dataset-\d+)_([^_]+)_", stem)
    return f"{m.group(1)}/{m.group(2)}" if m else Path(path).parent.name or "unknown"


def normalize_floor(seq: PosedSequence, target: TargetSkeleton) -> tuple[PosedSequence, float]:
    """Shift the sequence so the floor (robust estimate, toes 1 cm above) is at z = 0."""
    floor_z = float(training_arrays(seq, target)["floor_z"])
    p = seq.p_world_root.copy()
    p[:, 2] -= floor_z
    return PosedSequence(seq.R_world_root, p, seq.local_rots, seq.fps), floor_z


class ClipProcessor:
    """BVH clip -> sequence records (mirror and shape variants), caching the β fit per rig."""

    def __init__(self, model: Any, rigs: Sequence[RigMap] | None = None) -> None:
        """`model`: a BodyModel; `rigs`: the rig maps a clip may use (None: the built-ins)."""
        self.model = model
        self.rigs = list(rigs) if rigs is not None else rigs_from_args(None)
        self._fits: dict[FitKey, tuple[TargetSkeleton, float]] = {}
        self._grad: np.ndarray | None = None

    def source_rig(self, clip: BvhClip) -> SourceRig:
        """The clip's rig: the only one given, else the one its joint names select."""
        try:
            rig = self.rigs[0] if len(self.rigs) == 1 else detect_rig(clip.skeleton, self.rigs)
            return rig.resolve(clip.skeleton)
        except ValueError as exc:
            raise ValueError(f"{clip.path}: {exc}") from None

    def sample_shape(self, rng: np.random.Generator) -> TargetSkeleton:
        """A random body (heights 1.50-1.95 m), see `shape.sample_betas`."""
        if self._grad is None:
            self._grad = height_gradient(self.model)
        return skeleton_from_model(self.model, sample_betas(self.model, rng, grad=self._grad))

    @staticmethod
    def fit_key(clip: BvhClip, rig: SourceRig) -> FitKey:
        """What a β fit is shared by: the rig and the skeleton's offsets (to 0.001 unit)."""
        return (rig.name, np.round(clip.skeleton.offsets, 3).tobytes())

    def add_fits(self, fits: dict[FitKey, tuple[TargetSkeleton, float]]) -> None:
        """Use these fits (skeleton, RMS residual) for clips with their keys."""
        self._fits.update(fits)

    @property
    def fits(self) -> dict[FitKey, tuple[TargetSkeleton, float]]:
        """The fits made or added so far, by key."""
        return dict(self._fits)

    def fitted(self, clip: BvhClip, rig: SourceRig) -> tuple[TargetSkeleton, float]:
        """Target skeleton fitted to the clip's skeleton (cached by `fit_key`)."""
        key = self.fit_key(clip, rig)
        if key not in self._fits:
            betas, resid = fit_betas(self.model, clip, rig)
            self._fits[key] = (skeleton_from_model(self.model, betas), resid)
        return self._fits[key]

    def retargeted(self, clip: BvhClip) -> tuple[Retargeted, TargetSkeleton, Retargeter]:
        """The clip on its fitted skeleton, in the source's world (Z-up, metres)."""
        rig = self.source_rig(clip)
        target, _ = self.fitted(clip, rig)
        rt = Retargeter(target, rig)
        return rt.retarget(clip), target, rt

    def posed(self, clip: BvhClip) -> tuple[PosedSequence, TargetSkeleton, Retargeter]:
        """Retargeted sequence (floor at z = 0) on the fitted skeleton."""
        r, target, rt = self.retargeted(clip)
        seq = PosedSequence(r.R_world_root, r.p_world_root, r.local_rots, r.fps)
        seq, _ = normalize_floor(seq, target)
        return seq, target, rt

    def records(self, path: str | Path, n_shapes: int,
                rng: np.random.Generator) -> list[SequenceRecord]:
        """
        The clip and its mirror image, each with 1 + n_shapes shape variants.

        `path`: a BVH file (retargeted, β fitted), or an AMASS npz (its own β; `.npz`).
        """
        if str(path).endswith(".npz"):
            data = read_amass(path)
            fitted = skeleton_from_model(self.model, data["betas"])
            try:
                seq = amass_sequence(data, fitted)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from None
            seq, _ = normalize_floor(seq, fitted)
            source, error = "amass", float("nan")
        else:
            clip = read_bvh(path)
            r, fitted, rt = self.retargeted(clip)
            error = rt.normalized_error(clip, r)[0]
            source = rt.rig.name
            seq, _ = normalize_floor(PosedSequence(r.R_world_root, r.p_world_root,
                                                   r.local_rots, r.fps), fitted)
        shapes = [fitted] + [self.sample_shape(rng) for _ in range(n_shapes)]
        name = Path(path).name.split(".")[0]
        out = []
        for mirrored in (False, True):
            base = mirror(seq) if mirrored else seq
            variants, floors = [], []
            shared: dict[str, np.ndarray] = {}
            for target in shapes:
                moved = base if target is fitted else scale_trajectory(base, fitted, target)
                arr = training_arrays(moved, target)
                variants.append({k: arr[k] for k in PER_VARIANT})
                floors.append(float(arr["floor_z"]))
                shared = {k: arr[k] for k in SHARED}
            out.append(SequenceRecord(
                name=name + ("_mirror" if mirrored else ""), clip=str(path),
                content=clip_content(path), mirrored=mirrored, shared=shared,
                variants=variants, betas=np.stack([t.betas for t in shapes]),
                heights=np.array([t.height for t in shapes]), floor_z=np.array(floors),
                source=source, retarget_error_m=error))
        return out


def split_clips(paths: Sequence[str], seed: int, val_fraction: float) -> dict[str, int]:
    """Clip -> split (0 train, 1 val), deterministic in (sorted paths, seed)."""
    names = sorted(set(paths))
    order = np.random.default_rng(seed).permutation(len(names))
    n_val = int(round(val_fraction * len(names)))
    val = {names[i] for i in order[:n_val]}
    return {n: int(n in val) for n in names}


class TrainingSetWriter:
    """Appends sequence records to an HDF5 training set."""

    def __init__(self, path: str | Path, n_variants: int, attrs: dict[str, Any]) -> None:
        """Create (overwrite) `path` for sequences with `n_variants` shape variants each."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = h5py.File(self.path, "w")
        self.S = n_variants
        self.n = 0
        self.meta: dict[str, list[Any]] = {k: [] for k in (
            "name", "clip", "content", "mirrored", "split", "start", "length", "betas",
            "height", "floor_z")}
        g = self.f.create_group("frames")
        for k in SHARED:
            g.create_dataset(k, (0,) + FIELD_SHAPES[k], np.float32,
                             maxshape=(None,) + FIELD_SHAPES[k],
                             chunks=(CHUNK,) + FIELD_SHAPES[k], compression="lzf")
        for k in PER_VARIANT:
            dt = np.uint8 if k == "contacts" else np.float32
            g.create_dataset(k, (self.S, 0) + FIELD_SHAPES[k], dt,
                             maxshape=(self.S, None) + FIELD_SHAPES[k],
                             chunks=(1, CHUNK) + FIELD_SHAPES[k], compression="lzf")
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.f.attrs["format_version"] = FORMAT_VERSION
        self.f.attrs["fps"] = 30.0

    def add(self, rec: SequenceRecord, split: int) -> None:
        """Append one sequence."""
        T = rec.length
        g = self.f["frames"]
        for k in SHARED:
            d = g[k]
            d.resize(self.n + T, axis=0)
            d[self.n:self.n + T] = rec.shared[k]
        for k in PER_VARIANT:
            d = g[k]
            d.resize(self.n + T, axis=1)
            d[:, self.n:self.n + T] = np.stack([v[k] for v in rec.variants]).astype(d.dtype)
        m = self.meta
        for k, v in (("name", rec.name), ("clip", rec.clip), ("content", rec.content),
                     ("mirrored", rec.mirrored), ("split", split), ("start", self.n),
                     ("length", T), ("betas", rec.betas), ("height", rec.heights),
                     ("floor_z", rec.floor_z)):
            m[k].append(v)
        self.n += T

    def close(self) -> None:
        """Write the sequence table and close the file."""
        g = self.f.create_group("seq")
        str_dt = h5py.string_dtype()
        for k in ("name", "clip", "content"):
            g.create_dataset(k, data=np.array(self.meta[k], dtype=object), dtype=str_dt)
        g["mirrored"] = np.array(self.meta["mirrored"], dtype=bool)
        g["split"] = np.array(self.meta["split"], dtype=np.uint8)
        g["start"] = np.array(self.meta["start"], dtype=np.int64)
        g["length"] = np.array(self.meta["length"], dtype=np.int64)
        empty = (0, self.S)
        g["betas"] = (np.array(self.meta["betas"], dtype=np.float32)
                      if self.meta["betas"] else np.zeros(empty + (16,), np.float32))
        g["height"] = (np.array(self.meta["height"], dtype=np.float32)
                       if self.meta["height"] else np.zeros(empty, np.float32))
        g["floor_z"] = (np.array(self.meta["floor_z"], dtype=np.float32)
                        if self.meta["floor_z"] else np.zeros(empty, np.float32))
        self.f.attrs["num_frames"] = self.n
        self.f.attrs["num_sequences"] = len(self.meta["name"])
        self.f.close()


def stats(path: str | Path) -> dict[str, Any]:
    """Summary of a training set: minutes, frames, contents, height distribution, splits."""
    with h5py.File(path, "r") as f:
        g = f["seq"]
        length = g["length"][:]
        split = g["split"][:]
        mirrored = g["mirrored"][:]
        content = [c.decode() if isinstance(c, bytes) else c for c in g["content"][:]]
        height = g["height"][:]
        fps = float(f.attrs["fps"])
        n_var = int(f["frames/T_world_root"].shape[0])
        contacts = f["frames/contacts"][0]
    out: dict[str, Any] = {"fps": fps, "shape_variants": n_var}
    for name, sel in (("train", split == 0), ("val", split == 1)):
        out[name] = {
            "sequences": int(sel.sum()),
            "clips": int((sel & ~mirrored).sum()),
            "frames": int(length[sel].sum()),
            "minutes": float(length[sel].sum() / fps / 60.0),  # mirrored copies included
            "minutes_unmirrored": float(length[sel & ~mirrored].sum() / fps / 60.0),
            "frames_with_variants": int(length[sel].sum() * n_var),
        }
    per_content: dict[str, float] = {}
    for c, n, m in zip(content, length, mirrored):
        if not m:
            per_content[c] = per_content.get(c, 0.0) + n / fps / 60.0
    out["minutes_per_content"] = {k: round(v, 2) for k, v in sorted(per_content.items())}
    h = height.ravel()
    if h.size:
        edges = np.arange(1.40, 2.05, 0.05)
        hist, _ = np.histogram(h, edges)
        out["height"] = {
            "fitted_actor": [float(x) for x in np.unique(np.round(height[:, 0], 3))][:10],
            "min": float(h.min()), "max": float(h.max()), "mean": float(h.mean()),
            "histogram": {f"{a:.2f}-{a + 0.05:.2f}": int(n) for a, n in zip(edges, hist)},
        }
    if contacts.size:
        out["contact_rate"] = {str(j): round(float(contacts[:, j].mean()), 3)
                               for j in (3, 4, 6, 7, 9, 10, 19, 20)}
    out["short_sequences_lt_128"] = int((length < 128).sum())
    return out


# -- reading ---------------------------------------------------------------------------------
class TrainingSet:
    """
    Random windows of a training-set file, without loading it into RAM.

    The file is opened lazily in each process (safe with DataLoader workers). A window comes
    from a sequence drawn with probability proportional to its length, a uniformly drawn
    shape variant and start; sequences shorter than the window are padded by repeating the
    last frame with `mask` False (the reference's padding rule, §5.3).
    """

    def __init__(self, path: str | Path, split: str = "train",
                 variants: Sequence[int] | None = None, in_memory: bool = False) -> None:
        """
        Open a training set for sampling.

        `split`: "train", "val" or "all"; `variants`: shape variants to use (None: all);
        `in_memory`: read the frame arrays into RAM once (about 1.3 kB per frame and shape
        variant) for fast vectorized batches, instead of reading each window from disk.
        """
        self.path = str(path)
        with h5py.File(self.path, "r") as f:
            sp = f["seq/split"][:]
            self._start = f["seq/start"][:]
            self._length = f["seq/length"][:]
            self._betas = f["seq/betas"][:]
            self.names = [n.decode() if isinstance(n, bytes) else n for n in f["seq/name"][:]]
            self.num_variants = int(f["frames/T_world_root"].shape[0])
        want = {"train": sp == 0, "val": sp == 1, "all": np.ones_like(sp, bool)}
        if split not in want:
            raise ValueError(f"split must be train, val or all, not {split!r}")
        self.indices = np.nonzero(want[split] & (self._length > 0))[0]
        self.variants = np.arange(self.num_variants) if variants is None else np.asarray(
            variants)
        lengths = self._length[self.indices].astype(np.float64)
        self._p = lengths / lengths.sum() if lengths.size else lengths
        self._f: h5py.File | None = None
        self._pid = -1
        self._mem: dict[str, np.ndarray] | None = None
        if in_memory:
            with h5py.File(self.path, "r") as f:
                self._mem = {k: f["frames"][k][...] for k in SHARED + PER_VARIANT}

    def _file(self) -> h5py.File:
        if self._f is None or self._pid != os.getpid():
            self._f = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._f

    @property
    def num_frames(self) -> int:
        """Frames in this split (one shape variant)."""
        return int(self._length[self.indices].sum())

    def __len__(self) -> int:
        """Windows per epoch, as in the reference: frames // 128."""
        return max(1, self.num_frames // 128) if self.indices.size else 0

    @property
    def sequence_lengths(self) -> np.ndarray:
        """Frames of each sequence in this split, (len(indices),), in `indices` order."""
        return self._length[self.indices]

    def window(self, seq: int, variant: int, start: int, length: int) -> dict[str, np.ndarray]:
        """A fixed window: sequence `seq` (file index), shape `variant`, frames from `start`."""
        f = self._file()["frames"]
        s0, n = int(self._start[seq]), int(self._length[seq])
        start = int(np.clip(start, 0, max(n - 1, 0)))
        stop = min(start + length, n)
        got = stop - start
        out: dict[str, np.ndarray] = {"betas": self._betas[seq, variant].astype(np.float32)}
        for k in SHARED:
            out[k] = f[k][s0 + start:s0 + stop]
        for k in PER_VARIANT:
            out[k] = f[k][variant, s0 + start:s0 + stop].astype(np.float32)
        if got < length:
            for k in SHARED + PER_VARIANT:
                pad = np.repeat(out[k][-1:], length - got, axis=0)
                out[k] = np.concatenate([out[k], pad], axis=0)
        mask = np.zeros(length, dtype=bool)
        mask[:got] = True
        out["mask"] = mask
        return out

    def sample_window(self, rng: np.random.Generator, length: int = 128) -> dict[str, np.ndarray]:
        """
        A random window of `length` frames (see the class doc for how it is drawn).

        Returns float32 betas (16,), body_quats (L,21,4), hand_quats (L,30,4), contacts
        (L,21), T_world_cpf, T_cpf_tm1_cpf_t, T_world_root (L,7), and mask (L,) bool.
        """
        seq = int(self.indices[rng.choice(self.indices.size, p=self._p)])
        variant = int(self.variants[rng.integers(self.variants.size)])
        n = int(self._length[seq])
        start = int(rng.integers(0, max(n - length, 0) + 1))
        return self.window(seq, variant, start, length)

    def draw(self, rng: np.random.Generator, batch_size: int,
             length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Random windows as (sequence, variant, start) arrays (B,), for `window`."""
        seq, var = self._draw_sequences(rng, batch_size)
        n = self._length[seq]
        start = np.floor(rng.random(batch_size) * (np.maximum(n - length, 0) + 1))
        return seq, var, start.astype(np.int64)

    def _draw_sequences(self, rng: np.random.Generator,
                        batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(sequence, variant) arrays (B,): sequences by sampling weight, variants uniformly."""
        seq = self.indices[rng.choice(self.indices.size, size=batch_size, p=self._p)]
        return seq, self.variants[rng.integers(self.variants.size, size=batch_size)]

    def sample_batch(self, rng: np.random.Generator, batch_size: int,
                     length: int = 128) -> dict[str, np.ndarray]:
        """`batch_size` random windows stacked along a new leading axis (B, L, ...)."""
        if self._mem is None:
            items = [self.sample_window(rng, length) for _ in range(batch_size)]
            return {k: np.stack([it[k] for it in items]) for k in items[0]}
        # In memory: draw all windows, then gather every field with one fancy index.
        seq, var, start = self.draw(rng, batch_size, length)
        n = self._length[seq]
        offs = start[:, None] + np.arange(length)[None, :]  # (B, L)
        mask = offs < n[:, None]
        idx = self._start[seq][:, None] + np.minimum(offs, n[:, None] - 1)
        out = {"betas": self._betas[seq, var].astype(np.float32), "mask": mask}
        for k in SHARED:
            out[k] = self._mem[k][idx]
        for k in PER_VARIANT:
            out[k] = self._mem[k][var[:, None], idx].astype(np.float32)
        return out

    def sample_warped_batch(self, rng: np.random.Generator, batch_size: int, length: int = 128,
                            time_warp: float = 0.2) -> dict[str, np.ndarray]:
        """Random windows replayed at speeds drawn from U[1 − time_warp, 1 + time_warp].

        Why: the styles the prior is scored on differ from the training clips in tempo as
        much as in pose, and the data has one tempo per clip. Same fields as `sample_batch`
        (in-memory sets only); see `warped_windows`.
        """
        if not 0.0 <= time_warp < 1.0:
            raise ValueError(f"time_warp must be in [0, 1), got {time_warp}")
        seq, var = self._draw_sequences(rng, batch_size)
        speed = rng.uniform(1.0 - time_warp, 1.0 + time_warp, batch_size)
        n = self._length[seq]
        # Frame 0's previous pose is the dropped raw frame: start at 1 so every window has one.
        last = n - 1 - np.ceil((length - 1) * speed).astype(np.int64)
        start = 1 + np.floor(rng.random(batch_size) * np.maximum(last, 0))
        return self.warped_windows(seq, var, np.minimum(start, n - 1), speed, length)

    def warped_windows(self, seq: np.ndarray, variant: np.ndarray, start: np.ndarray,
                       speed: np.ndarray, length: int) -> dict[str, np.ndarray]:
        """Windows (B, L, ...) whose frame k is source frame start + k·speed, interpolated.

        Rotations are slerped and positions lerped between the two source frames around
        each fractional index, contacts taken from the nearest; `T_cpf_tm1_cpf_t` is the
        motion from the warped previous frame (fractional index − speed), so the conditioning
        sees the new tempo. Past the sequence end frames repeat the last one, `mask` False.
        seq, variant, start (B,) int; speed (B,) float > 0.
        """
        if self._mem is None:
            raise ValueError("warped windows need a TrainingSet opened with in_memory=True")
        mem = self._mem
        n = self._length[seq][:, None]
        frac = start[:, None] + speed[:, None] * np.arange(length)[None, :]  # (B, L)
        mask = frac <= n - 1 + 1e-9
        frac = np.minimum(frac, n - 1)
        s0 = self._start[seq][:, None]
        v = variant[:, None]

        def at(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            lo = np.floor(f).astype(np.int64)
            hi = np.minimum(lo + 1, n - 1)
            return s0 + lo, s0 + hi, (f - lo)

        def rotations(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, a: np.ndarray,
                      per_variant: bool) -> np.ndarray:
            q0, q1 = (q[v, lo] if per_variant else q[lo]), (q[v, hi] if per_variant else q[hi])
            a = a.reshape(a.shape + (1,) * (q0.ndim - a.ndim - 1))
            return quat_slerp(q0.astype(np.float64), q1.astype(np.float64),
                              np.broadcast_to(a, q0.shape[:-1]))

        def poses(key: str, f: np.ndarray) -> np.ndarray:
            lo, hi, a = at(f)
            T0, T1 = mem[key][v, lo].astype(np.float64), mem[key][v, hi].astype(np.float64)
            xyz = T0[..., 4:] + a[..., None] * (T1[..., 4:] - T0[..., 4:])
            return np.concatenate([quat_slerp(T0[..., :4], T1[..., :4], a), xyz], axis=-1)

        lo, hi, a = at(frac)
        T_world_cpf = poses("T_world_cpf", frac)
        T_prev = poses("T_world_cpf", np.maximum(frac - speed[:, None], 0.0))
        nearest = s0 + np.rint(frac).astype(np.int64)
        out = {
            "betas": self._betas[seq, variant].astype(np.float32), "mask": mask,
            "body_quats": rotations(mem["body_quats"], lo, hi, a, False).astype(np.float32),
            "hand_quats": rotations(mem["hand_quats"], lo, hi, a, False).astype(np.float32),
            "T_world_cpf": T_world_cpf.astype(np.float32),
            "T_cpf_tm1_cpf_t": se3_relative(T_prev, T_world_cpf).astype(np.float32),
            "T_world_root": poses("T_world_root", frac).astype(np.float32),
            "contacts": mem["contacts"][v, nearest].astype(np.float32),
        }
        return out

    def iter_batches(self, seed: int, batch_size: int, length: int = 128
                     ) -> Iterator[dict[str, np.ndarray]]:
        """Endless random batches (deterministic in seed)."""
        rng = np.random.default_rng(seed)
        while True:
            yield self.sample_batch(rng, batch_size, length)


# -- preparing, in worker processes or in this one -----------------------------------------
#: The worker's clip processor (set by `_start_worker`: one per process, with its β-fit cache).
_PROC: ClipProcessor | None = None


def _start_worker(model: Any, rigs: Sequence[RigMap] | None) -> None:
    """Pool initializer: one torch thread (β fits are many tiny evaluations), a processor."""
    import torch

    global _PROC
    torch.set_num_threads(1)
    _PROC = ClipProcessor(model, rigs)


def _proc() -> ClipProcessor:
    assert _PROC is not None, "_start_worker was not called in this process"
    return _PROC


def _clip_fit_key(path: str) -> FitKey | None:
    """The β-fit key of a BVH clip; None for AMASS or a clip that fails (it is reported later)."""
    if path.endswith(".npz"):
        return None
    try:
        clip = read_bvh(path)
        return ClipProcessor.fit_key(clip, _proc().source_rig(clip))
    except ValueError:
        return None


def _clip_fit(path: str) -> tuple[TargetSkeleton, float] | None:
    """The β fit of a clip (None if it fails: its clips then fit themselves, and fail later)."""
    try:
        clip = read_bvh(path)
        return _proc().fitted(clip, _proc().source_rig(clip))
    except ValueError:
        return None


def _clip_records(task: tuple[str, int, int, int, dict[FitKey, tuple[TargetSkeleton, float]]]
                  ) -> tuple[list[SequenceRecord], str | None]:
    """The records of clip `i` (its shape samples seeded by (seed, i)), or the error."""
    path, n_shapes, seed, i, fits = task
    proc = _proc()
    proc.add_fits(fits)
    try:
        return proc.records(path, n_shapes, np.random.default_rng([seed, i])), None
    except ValueError as exc:  # a malformed clip: report and go on
        return [], f"{path}: {exc}"


@contextmanager
def _mapper(model: Any, rigs: Sequence[RigMap] | None, workers: int
            ) -> Iterator[Callable[[Callable[[Any], Any], Sequence[Any]], Iterator[Any]]]:
    """An ordered lazy map over `workers` spawned processes, or in this one (workers 1)."""
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")  # no forked torch / HDF5 state
        with ctx.Pool(workers, _start_worker,
                      (model, list(rigs) if rigs is not None else None)) as pool:
            yield lambda fn, items: pool.imap(fn, items)
        return
    import torch

    global _PROC
    threads = torch.get_num_threads()
    _start_worker(model, rigs)
    try:
        yield lambda fn, items: map(fn, items)
    finally:
        _PROC = None
        torch.set_num_threads(threads)


def prepare(paths: Sequence[str | Path], out: str | Path, model: Any, seed: int = 0,
            n_shapes: int = 0, val_fraction: float = 0.05, rigs: Sequence[RigMap] | None = None,
            progress: bool = True, attrs: dict[str, Any] | None = None,
            workers: int = 1) -> dict[str, Any]:
    """
    Write the training set for BVH (and AMASS .npz) `paths`; returns its stats (JSON too).

    Each BVH clip goes through its rig map (`rigs`; default: detected among the built-ins).
    Deterministic in (sorted paths, seed), whatever `workers` (processes; 1: this one): the
    clips sharing a rig and skeleton share one β fit, made on the first of them in sorted
    order before any clip is processed; each clip's shape samples use a generator seeded by
    (seed, the clip's index in sorted order); records are written in sorted order; the work
    runs on one torch thread per process. Processes are spawned (no forked torch or HDF5
    state), so a script calling this with workers > 1 needs the `if __name__ == "__main__"`
    guard. The stats add per-source counts (clips, unmirrored minutes, mean retargeting
    error) and each clip's retargeting error.
    """
    from tqdm import tqdm

    clips = sorted(str(p) for p in paths)
    splits = split_clips(clips, seed, val_fraction)
    a = {"seed": seed, "shape_augmentations": n_shapes, "val_fraction": val_fraction,
         "license": BANDAI_LICENSE, "num_clips": len(clips)}
    a.update(attrs or {})
    failed: list[str] = []
    sources: dict[str, dict[str, Any]] = {}
    errors: dict[str, tuple[str, float]] = {}
    with _mapper(model, rigs, max(1, min(workers, len(clips)))) as pmap:
        first: dict[FitKey, str] = {}
        for p, key in zip(clips, pmap(_clip_fit_key, clips)):
            if key is not None:
                first.setdefault(key, p)
        fits = {k: f for k, f in zip(first, pmap(_clip_fit, list(first.values())))
                if f is not None}
        writer = TrainingSetWriter(out, 1 + n_shapes, a)
        try:
            tasks = [(p, n_shapes, seed, i, fits) for i, p in enumerate(clips)]
            for p, (recs, error) in zip(clips, tqdm(pmap(_clip_records, tasks), total=len(clips),
                                                    desc="prepare-data", disable=not progress)):
                if error is not None:
                    failed.append(error)
                    continue
                for r in recs:
                    writer.add(r, splits[p])
                src = sources.setdefault(recs[0].source, {"clips": 0, "minutes": 0.0})
                src["clips"] += 1
                src["minutes"] += recs[0].length / 30.0 / 60.0
                if np.isfinite(recs[0].retarget_error_m):
                    errors[p] = (recs[0].source, recs[0].retarget_error_m)
            if fits:
                writer.f.attrs["beta_fit_rms_m"] = max(r for _, r in fits.values())
            writer.f.attrs["failed_clips"] = json.dumps(failed)
        finally:
            writer.close()
    st = stats(out)
    st["failed_clips"] = failed
    for name, src in sources.items():
        src["minutes"] = round(src["minutes"], 2)
        mine = [e for s, e in errors.values() if s == name]
        if mine:
            src["mean_retarget_error_m"] = round(float(np.mean(mine)), 4)
    st["sources"] = sources
    st["retarget_error_m"] = {p: round(e, 4) for p, (_, e) in errors.items()}
    Path(str(out) + ".stats.json").write_text(json.dumps(st, indent=2))
    return st
