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
Build the open default body model (an SMPL-H-layout npz) from the `anny` package.

anny (Apache-2.0 code, CC0 MakeHuman assets) is a build-time tool only: it is imported lazily
here and nowhere else. Install it in its own venv, e.g.::

    python3 -m venv .venv-anny && .venv-anny/bin/pip install torch==2.13.0 anny==0.6.2 scipy
    .venv-anny/bin/python -m egoallo_ros.body.build_anny --out egoallo_ros/assets/body_model.npz

What the build does, in order:

1. Sample adult anny bodies (morphological age 18..80, any gender, anny's own calibrated
   height/weight/muscle/proportion distributions) and read their rest meshes and bone heads.
2. Rotate anny's frame (Z up, -Y forward) into SMPL's (Y up, +Z forward, +X the body's left).
3. Map anny's 104-bone rig onto the 52 SMPL-H joints; bones that collapse give their skinning
   weights to the joint they map to (always the mapped ancestor).
4. Repose every sample from anny's A-pose into SMPL-H's rest pose (T-pose: arms straight out
   along ±X, palms down, fingers straight, legs straight) by LBS with the merged weights.
5. Shape basis: β₀ is the per-vertex regression on standardized stature, β₁..β₁₅ the principal
   components of the rest, each scaled so the samples' coefficients have unit variance.
6. Joint regressor: non-negative, sum-to-one weights on nearby vertices, fitted so that it
   reproduces the T-posed joints of all samples from their 16-β reconstructions.
7. CPF vertices: the two most forward vertices of each eyeball.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import time

import numpy as np

from egoallo_ros.body.joints import JOINT_NAMES, SMPLH_PARENT_INDICES

NUM_BETAS = 16
_FINGER_TO_ANNY = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}

# anny (x, y, z) = (left, back, up)  ->  SMPL (x, y, z) = (left, up, forward).
_ANNY_TO_SMPL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _bone_to_joint(bone: str) -> str:
    """SMPL-H joint that absorbs an anny bone's skinning weights (collapsed bones -> ancestor)."""
    side = {"L": "left", "R": "right"}.get(bone[-1]) if bone[-2:] in (".L", ".R") else None
    name = bone[:-2] if side else bone
    centre = {
        "root": "pelvis", "spine05": "pelvis", "spine04": "spine1", "spine03": "spine1",
        "spine02": "spine2", "spine01": "spine3", "neck01": "neck", "neck02": "neck",
        "neck03": "neck", "head": "head",
    }
    if side is None:
        return centre[name]
    if name == "eye":
        return "head"
    if name.startswith("finger"):
        finger, segment = name[len("finger"):].split("-")
        label = {v: k for k, v in _FINGER_TO_ANNY.items()}[int(finger)]
        return f"{side}_{label}{segment}"
    if name.startswith("toe"):
        return f"{side}_foot"
    sided = {
        "pelvis": "pelvis", "upperleg01": "hip", "upperleg02": "hip", "lowerleg01": "knee",
        "lowerleg02": "knee", "foot": "ankle", "clavicle": "collar", "shoulder01": "collar",
        "upperarm01": "shoulder", "upperarm02": "shoulder", "lowerarm01": "elbow",
        "lowerarm02": "elbow", "wrist": "wrist", "metacarpal1": "wrist", "metacarpal2": "wrist",
        "metacarpal3": "wrist", "metacarpal4": "wrist",
    }[name]
    return "pelvis" if sided == "pelvis" else f"{side}_{sided}"


def _joint_sources(joint: str) -> list[str]:
    """anny bones whose heads (averaged) give an SMPL-H joint's position."""
    side, _, rest = joint.partition("_")
    s = {"left": "L", "right": "R"}.get(side)
    if s is None:
        return {"pelvis": ["root"], "spine1": ["spine04"], "spine2": ["spine02"],
                "spine3": ["spine01"], "neck": ["neck01"], "head": ["head"]}[joint]
    if rest == "foot":  # SMPL's toe joint sits at the ball of the foot
        return [f"toe{k}-1.{s}" for k in range(1, 6)]
    if rest[:-1] in _FINGER_TO_ANNY:
        return [f"finger{_FINGER_TO_ANNY[rest[:-1]]}-{rest[-1]}.{s}"]
    return [{"hip": "upperleg01", "knee": "lowerleg01", "ankle": "foot", "collar": "clavicle",
             "shoulder": "upperarm01", "elbow": "lowerarm01", "wrist": "wrist"}[rest] + f".{s}"]


# --------------------------------------------------------------------------------------------
# Step 1: the only part that touches anny.


def _sample_anny(num_samples: int, seed: int) -> dict:
    """Adult anny rest meshes (N, V, 3) and bone heads (N, 104, 3) in anny's frame."""
    try:
        import anny
        from anny.shape_distribution import SimpleShapeDistribution
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the build venv
        raise RuntimeError(
            "building the body model needs the `anny` package (a build-time tool, not a "
            "runtime dependency): python3 -m venv .venv-anny && .venv-anny/bin/pip install "
            "torch==2.13.0 anny==0.6.2 scipy, then run this with .venv-anny/bin/python"
        ) from exc
    torch.manual_seed(seed)
    model = anny.Anny()
    labels = list(model.phenotype_labels)
    ages = torch.distributions.Uniform(torch.tensor(18.0, dtype=model.dtype),
                                       torch.tensor(80.0, dtype=model.dtype))
    _, pheno = SimpleShapeDistribution(model, morphological_age_distribution=ages).sample(
        num_samples)
    params = torch.stack([pheno[k].to(model.dtype) for k in labels], dim=1)
    empty = params.new_zeros(num_samples, 0)
    with torch.no_grad():
        coeffs = model._get_phenotype_blendshape_coefficients(params, empty, empty)
        rest = model.get_rest_model(coeffs)
    num_verts = model.template_vertices.shape[0]
    weights = np.zeros((num_verts, model.bone_count))
    idx = model.vertex_bone_indices.numpy()
    np.add.at(weights, (np.arange(num_verts)[:, None].repeat(idx.shape[1], 1), idx),
              model.vertex_bone_weights.numpy())
    return {
        "verts": rest["rest_vertices"].double().numpy(),
        "heads": rest["rest_bone_heads"].double().numpy(),
        "faces": model.faces.numpy().astype(np.int64),
        "weights": weights,
        "bone_labels": list(model.bone_labels),
        "phenotypes": {k: pheno[k].double().numpy() for k in labels},
        "anny_version": getattr(anny, "__version__", "unknown"),
    }


# --------------------------------------------------------------------------------------------
# Steps 2-4: frame, rig mapping, T-pose.


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotations (..., 3, 3) taking directions a (..., 3) onto b (..., 3)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)[..., None, None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    return np.eye(3) + K + K @ K / (1.0 + c)  # a is never opposite b here


def _frame(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Orthonormal frames (..., 3, 3) with columns a, b⊥a, a×b."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(a * b, axis=-1, keepdims=True) * a
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack((a, b, np.cross(a, b)), axis=-1)


def _t_pose_rotations(J: np.ndarray, tips: dict[str, np.ndarray]) -> np.ndarray:
    """
    Global rotations (N, 52, 3, 3) that take the A-posed joints J (N, 52, 3) to a T-pose.

    tips[name] (N, 3): a point past each distal finger joint (its segment's far end).
    """
    n = J.shape[0]
    ix = {name: i for i, name in enumerate(JOINT_NAMES)}
    G = np.broadcast_to(np.eye(3), (n, 52, 3, 3)).copy()

    def seg(a: str, b: str) -> np.ndarray:
        return J[:, ix[b]] - J[:, ix[a]]

    def rot(R: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.einsum("nab,nb->na", R, v)

    for side, sign in (("left", 1.0), ("right", -1.0)):
        out = np.broadcast_to(np.array([sign, 0.0, 0.0]), (n, 3))
        # Arm straight out along ±X.
        sh, el, wr = ix[f"{side}_shoulder"], ix[f"{side}_elbow"], ix[f"{side}_wrist"]
        G[:, sh] = _rot_between(seg(f"{side}_shoulder", f"{side}_elbow"), out)
        forearm = rot(G[:, sh], seg(f"{side}_elbow", f"{side}_wrist"))
        G[:, el] = _rot_between(forearm, out) @ G[:, sh]
        # Hand along the arm, palm down: fingers along ±X, index side forward (+Z).
        src = _frame(seg(f"{side}_wrist", f"{side}_middle1"),
                     seg(f"{side}_pinky1", f"{side}_index1"))
        dst = _frame(out, np.broadcast_to(np.array([0.0, 0.0, 1.0]), (n, 3)))
        G[:, wr] = dst @ np.swapaxes(src, -1, -2)
        for finger in ("index", "middle", "pinky", "ring", "thumb"):
            names = [f"{side}_{finger}{k}" for k in (1, 2, 3)]
            d1 = rot(G[:, wr], seg(names[0], names[1]))
            if finger != "thumb":  # fingers flat in the palm plane, spread kept
                d1_flat = d1 * np.array([1.0, 0.0, 1.0])
                G[:, ix[names[0]]] = _rot_between(d1, d1_flat) @ G[:, wr]
                d1 = d1_flat
            else:
                G[:, ix[names[0]]] = G[:, wr]
            far = [seg(names[1], names[2]), tips[names[2]] - J[:, ix[names[2]]]]
            for k in (1, 2):  # straighten the two distal segments along the first
                prev = G[:, ix[names[k - 1]]]
                G[:, ix[names[k]]] = _rot_between(rot(prev, far[k - 1]), d1) @ prev
    for side in ("left", "right"):
        hip, knee = ix[f"{side}_hip"], ix[f"{side}_knee"]
        thigh = seg(f"{side}_hip", f"{side}_knee")
        down = thigh * np.array([1.0, 1.0, 0.0])  # no forward lean, lateral spread kept
        G[:, hip] = _rot_between(thigh, down)
        G[:, knee] = _rot_between(rot(G[:, hip], seg(f"{side}_knee", f"{side}_ankle")),
                                  down) @ G[:, hip]
        # Ankles and toes keep their rest (world) orientation: feet stay flat.
    return G


def _repose(verts: np.ndarray, J: np.ndarray, weights: np.ndarray,
            G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LBS by global rotations G (N, 52, 3, 3) about the rest joints; pelvis fixed."""
    parents = (-1,) + tuple(p + 1 for p in SMPLH_PARENT_INDICES)
    J_new = J.copy()
    for j in range(1, 52):
        p = parents[j]
        J_new[:, j] = J_new[:, p] + np.einsum("nab,nb->na", G[:, p], J[:, j] - J[:, p])
    t = J_new - np.einsum("njab,njb->nja", G, J)  # (N, 52, 3)
    A = np.concatenate((G, t[..., None]), axis=-1)  # (N, 52, 3, 4)
    out = np.empty_like(verts)
    for i in range(verts.shape[0]):
        M = np.einsum("vj,jab->vab", weights, A[i])
        out[i] = np.einsum("vab,vb->va", M[..., :3], verts[i]) + M[..., 3]
    return out, J_new


# --------------------------------------------------------------------------------------------
# Steps 5-7: shape basis, regressor, CPF vertices.


def _shape_basis(X: np.ndarray, stature: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (3V,), directions (16, 3V), coefficients (N, 16) with unit variance per column."""
    mean = X.mean(axis=0)
    D = X - mean
    h = (stature - stature.mean()) / stature.std()
    d0 = h @ D / len(h)  # regression on standardized stature: β₀ = height in SDs
    R = D - h[:, None] * d0
    _, S, Vt = np.linalg.svd(R, full_matrices=False)
    k = NUM_BETAS - 1
    scale = S[:k] / np.sqrt(len(h))
    dirs = np.concatenate((d0[None], Vt[:k] * scale[:, None]), axis=0)
    coeffs = np.concatenate((h[:, None], (R @ Vt[:k].T) / scale), axis=1)
    return mean, dirs, coeffs


def _fit_regressor(V_rec: np.ndarray, J: np.ndarray, candidates: int = 400) -> np.ndarray:
    """Non-negative, sum-to-one J_regressor (52, V) with J ≈ reg · V over all samples."""
    from scipy.optimize import nnls

    n, num_verts, _ = V_rec.shape
    reg = np.zeros((52, num_verts))
    mean_v, mean_j = V_rec.mean(axis=0), J.mean(axis=0)
    lam = 10.0 * np.sqrt(n)
    for j in range(52):
        near = np.argsort(np.linalg.norm(mean_v - mean_j[j], axis=1))[:candidates]
        A = V_rec[:, near, :].transpose(0, 2, 1).reshape(n * 3, candidates)
        b = J[:, j, :].reshape(n * 3)
        A = np.vstack((A, lam * np.ones((1, candidates))))
        b = np.concatenate((b, [lam]))
        w, _ = nnls(A, b, maxiter=50 * candidates)
        reg[j, near] = w / w.sum()
    return reg


def _cpf_vertices(verts: np.ndarray, weights: np.ndarray, bone_labels: list[str]) -> tuple:
    """(right_a, right_b, left_a, left_b): the two most forward (+Z) vertices of each eye."""
    ids = []
    for bone in ("eye.R", "eye.L"):
        eye = np.flatnonzero(weights[:, bone_labels.index(bone)] > 0.5)
        if len(eye) < 2:
            raise RuntimeError(f"anny mesh has no vertices skinned to {bone}")
        order = eye[np.argsort(-verts[eye, 2])]
        ids += [int(order[0]), int(order[1])]
    return tuple(ids)


# --------------------------------------------------------------------------------------------


def build(out_path: str | Path, num_samples: int = 400, seed: int = 0,
          verbose: bool = True) -> dict:
    """Build the SMPL-H-layout npz at `out_path` from anny; return a summary dict."""
    t0 = time.time()
    log = print if verbose else (lambda *a: None)
    data = _sample_anny(num_samples, seed)
    labels = data["bone_labels"]
    verts = data["verts"] @ _ANNY_TO_SMPL.T  # (N, V, 3)
    heads = data["heads"] @ _ANNY_TO_SMPL.T  # (N, 104, 3)
    log(f'anny {data["anny_version"]}: {num_samples} samples, V={verts.shape[1]}, '
        f"{len(labels)} bones ({time.time() - t0:.1f}s)")

    # Rig mapping.
    bone_joint = np.array([JOINT_NAMES.index(_bone_to_joint(b)) for b in labels])
    weights = np.zeros((verts.shape[1], 52))
    for b, j in enumerate(bone_joint):
        weights[:, j] += data["weights"][:, b]
    weights /= weights.sum(axis=1, keepdims=True)
    J = np.stack([heads[:, [labels.index(b) for b in _joint_sources(name)]].mean(axis=1)
                  for name in JOINT_NAMES], axis=1)  # (N, 52, 3)
    dominant = weights.argmax(axis=1)
    tips = {}
    for name in JOINT_NAMES:
        if name[-1] == "3":  # distal finger joints: the segment runs to its vertices' centroid
            region = dominant == JOINT_NAMES.index(name)
            tips[name] = 2.0 * verts[:, region].mean(axis=1) - J[:, JOINT_NAMES.index(name)]

    # T-pose.
    G = _t_pose_rotations(J, tips)
    verts_t, joints_t = _repose(verts, J, weights, G)
    stature = verts_t[..., 1].max(axis=1) - verts_t[..., 1].min(axis=1)
    log(f"T-posed; stature {stature.min():.3f}..{stature.max():.3f} m "
        f"(mean {stature.mean():.3f}, sd {stature.std():.3f}) ({time.time() - t0:.1f}s)")

    # Shape basis.
    n, num_verts, _ = verts_t.shape
    mean, dirs, coeffs = _shape_basis(verts_t.reshape(n, -1), stature)
    V_rec = (mean + coeffs @ dirs).reshape(n, num_verts, 3)
    rec_err = np.linalg.norm(V_rec - verts_t, axis=-1)
    log(f"shape basis: reconstruction error mean {rec_err.mean() * 1e3:.2f} mm, "
        f"max {rec_err.max() * 1e3:.1f} mm")

    corr = {k: [float(np.corrcoef(coeffs[:, b], v)[0, 1]) for b in range(NUM_BETAS)]
            for k, v in data["phenotypes"].items()}
    for b in range(NUM_BETAS):
        log(f"  β{b:<2d} correlation with anny phenotypes: "
            + ", ".join(f"{k} {c[b]:+.2f}" for k, c in corr.items()))

    # Joint regressor.
    reg = _fit_regressor(V_rec, joints_t)
    j_err = np.linalg.norm(np.einsum("jv,nvc->njc", reg, V_rec) - joints_t, axis=-1)
    worst = JOINT_NAMES[int(j_err.max(axis=0).argmax())]
    log(f"regressor: joint error mean {j_err.mean() * 1e3:.2f} mm, max {j_err.max() * 1e3:.1f} "
        f"mm ({worst}) ({time.time() - t0:.1f}s)")

    template = mean.reshape(num_verts, 3)
    cpf_ids = _cpf_vertices(template, data["weights"], labels)
    kintree = np.zeros((2, 52), dtype=np.uint32)
    kintree[0, 0] = np.iinfo(np.uint32).max  # the SMPL-H root sentinel
    kintree[0, 1:] = np.array(SMPLH_PARENT_INDICES) + 1
    kintree[1] = np.arange(52)
    arrays = {
        "v_template": template.astype(np.float32),
        "shapedirs": dirs.reshape(NUM_BETAS, num_verts, 3).transpose(1, 2, 0).astype(np.float32),
        "posedirs": np.zeros((num_verts, 3, 51 * 9), dtype=np.float32),
        "J_regressor": reg.astype(np.float32),
        "weights": weights.astype(np.float32),
        "f": data["faces"].astype(np.int32),
        "kintree_table": kintree,
        "cpf_vertex_ids": np.array(cpf_ids, dtype=np.int32),
        "bs_style": np.array("lbs"),
        "bs_type": np.array("lrotmin"),
    }
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, **arrays)
    summary = {
        "path": str(out_path), "bytes": out_path.stat().st_size, "num_verts": num_verts,
        "num_faces": len(data["faces"]), "cpf_vertex_ids": cpf_ids,
        "stature_range": (float(stature.min()), float(stature.max())),
        "stature_mean": float(stature.mean()), "stature_sd": float(stature.std()),
        "reconstruction_error_mm": float(rec_err.mean() * 1e3),
        "joint_error_mm": float(j_err.mean() * 1e3), "phenotype_correlation": corr,
        "anny_version": data["anny_version"],
        "seconds": time.time() - t0,
    }
    log(f'wrote {out_path} ({summary["bytes"] / 1e6:.2f} MB)')
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command line: build the npz (run with the anny venv's python)."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    build(args.out, num_samples=args.samples, seed=args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
