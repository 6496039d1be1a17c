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

"""Mesh decimation: the body's rest mesh clustered to about 5,000 triangles for fast filling."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DecimatedMesh:
    """
    A vertex-clustered body mesh.

    keep (V',) original vertex ids; faces (F', 3) indices into `keep`; face_joint (F',) the
    52-joint index that dominates each face's skinning (to colour the feet by contact).
    """

    keep: np.ndarray
    faces: np.ndarray
    face_joint: np.ndarray


def decimate(verts: np.ndarray, faces: np.ndarray, weights: np.ndarray,
             cell_m: float) -> DecimatedMesh:
    """
    Vertex clustering on the rest mesh: one representative vertex per `cell_m` cube.

    verts (V, 3), faces (F, 3), weights (V, 52). The representative is an original vertex
    (the one nearest its cell's centroid), so the decimated mesh skins with the model's own
    weights; faces that collapse are dropped, duplicates kept once.
    """
    if cell_m <= 0:
        return DecimatedMesh(np.arange(len(verts)), faces.copy(), weights.argmax(1)[faces[:, 0]])
    keys = np.floor(verts / cell_m).astype(np.int64)
    _, cluster = np.unique(keys, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    n = int(cluster.max()) + 1
    centroid = np.zeros((n, 3))
    np.add.at(centroid, cluster, verts)
    centroid /= np.bincount(cluster, minlength=n)[:, None]
    dist = np.linalg.norm(verts - centroid[cluster], axis=1)
    order = np.lexsort((dist, cluster))  # by cluster, nearest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = cluster[order][1:] != cluster[order][:-1]
    rep = order[first]  # rep[c] = representative vertex of cluster c
    f = cluster[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f, src = f[ok], faces[ok]
    _, uniq = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    uniq.sort()
    f, src = f[uniq], src[uniq]
    face_joint = weights[src].sum(1).argmax(1)
    return DecimatedMesh(rep, f, face_joint)
