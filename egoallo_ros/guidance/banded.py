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

"""Symmetric block-banded matrices over time and their Cholesky solve, batched.

Every guidance residual touches at most three consecutive frames, so JᵀJ has nonzero blocks
only at (t, t), (t±1, t) and (t±2, t). On the CPU the whole band goes to LAPACK's banded
Cholesky (?pbtrf/?pbtrs) in one call, which runs level-3 kernels over the band where a
frame-by-frame loop of small torch kernels pays per-kernel overhead on every frame. Elsewhere
(a GPU) grouping K ≥ bandwidth consecutive frames into one "super-frame" turns the matrix into
a block-tridiagonal one, which a sequential block Cholesky factors in O(T) time and memory
(vs O(T³) / O(T²) dense); large blocks instead use a block-pentadiagonal Cholesky frame by
frame, which exploits that the second band only touches some variables. Tiny blocks (3×3
hand-joint chains) use block cyclic reduction everywhere: few, larger batched kernels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.linalg import get_lapack_funcs
from threadpoolctl import ThreadpoolController
import torch
from torch import Tensor


#: From this block size on, bandwidth-2 systems are factored frame by frame (block-pentadiagonal)
#: rather than as two-frame super-frames. Measured at T = 128, 1 thread: n = 153 (hands with
#: reprojection) 99 vs 200 ms; n = 63 (hands + wrist) 44 vs 24 ms (more, smaller kernels lose).
PENTADIAGONAL_MIN_BLOCK = 96

#: Up to this much work, B·(T·n)³, a system is factored as one dense matrix: a streamed window
#: (T ≈ 6) or a short chain is a few small kernels that way instead of a frame loop, whose
#: per-kernel overhead dominates there. About where the two meet at 1 thread.
DENSE_MAX_WORK = 2e7

#: On the CPU, systems with blocks larger than this (and bandwidth ≥ 1) are solved by LAPACK's
#: banded Cholesky. The guidance's coupled systems at T = 128, 1 thread, the solve alone, best
#: of 7 interleaved on the idle machine: n = 33 (body) 5.8 vs 14.3 ms, n = 57 (hands + wrist)
#: 10.7 vs 24.9 ms, n = 117 (with reprojection) 49.4 vs 65.8 ms against the torch paths below;
#: the 3×3 chains stay with cyclic reduction.
LAPACK_MIN_BLOCK = 16

#: From this block size on, Cholesky factors come from LAPACK's upper potrf (transposed): with
#: MKL at 1 thread on this CPU the lower one takes 2-3x as long at n = 117 (243 vs 83 µs) and
#: 114 (the hands + wrist super-frames); on tiny blocks the upper one is the slower.
UPPER_CHOLESKY_MIN = 48


@dataclass
class BlockBanded:
    """Lower band of a symmetric block-banded matrix, batched over B.

    diag (B, T, n, n) holds H[t, t]; off1 (B, T-1, n, n) holds H[t+1, t]; off2 (B, T-2, m, m)
    holds the last m ≤ n rows and columns of H[t+2, t], whose other entries are zero (m = n:
    the whole block; None = bandwidth 1). Upper blocks are the transposes.
    """

    diag: Tensor
    off1: Tensor | None
    off2: Tensor | None = None

    @property
    def bandwidth(self) -> int:
        """Number of nonzero sub-diagonal block bands (0, 1 or 2)."""
        return 2 if self.off2 is not None else (1 if self.off1 is not None else 0)

    def bands(self) -> list[Tensor | None]:
        """diag, off1, off2 as full n × n blocks (up to the bandwidth)."""
        off2 = self.off2
        n = self.diag.shape[-1]
        if off2 is not None and off2.shape[-1] < n:
            m = off2.shape[-1]
            off2 = torch.nn.functional.pad(off2, (n - m, 0, n - m, 0))
        return [self.diag, self.off1, off2][: self.bandwidth + 1]

    def matvec(self, x: Tensor) -> Tensor:
        """H @ x for x (B, T, n) -> (B, T, n).

        As per-frame contractions (einsum) and the second band on its own m × m blocks:
        batched matrix-vector `@` on CPU took 1.3 ms for one band at T = 128, n = 117, against
        0.16 ms.
        """
        y = torch.einsum("btij,btj->bti", self.diag, x)
        if self.off1 is not None and self.off1.shape[1] > 0:
            y[:, 1:] += torch.einsum("btij,btj->bti", self.off1, x[:, :-1])
            y[:, :-1] += torch.einsum("btji,btj->bti", self.off1, x[:, 1:])
        if self.off2 is not None and self.off2.shape[1] > 0:
            s = self.diag.shape[-1] - self.off2.shape[-1]
            y[:, 2:, s:] += torch.einsum("btij,btj->bti", self.off2, x[:, :-2, s:])
            y[:, :-2, s:] += torch.einsum("btji,btj->bti", self.off2, x[:, 2:, s:])
        return y

    def restrict(self, group: slice) -> BlockBanded:
        """The same band structure on a contiguous range of each frame's variables (views)."""
        n = self.diag.shape[-1]
        start, stop, _ = group.indices(n)
        off2 = None
        if self.off2 is not None:
            s = n - self.off2.shape[-1]
            if start >= s:
                off2 = self.off2[:, :, start - s:stop - s, start - s:stop - s]
            elif stop > s:
                full = self.bands()[2]
                assert full is not None
                off2 = full[:, :, group, group]
        return BlockBanded(self.diag[:, :, group, group],
                           None if self.off1 is None else self.off1[:, :, group, group], off2)

    def to_dense(self) -> Tensor:
        """The full symmetric matrix (B, T·n, T·n); only for references and small T."""
        B, T, n, _ = self.diag.shape
        H = self.diag.new_zeros(B, T, n, T, n)
        t = torch.arange(T, device=self.diag.device)
        H[:, t, :, t, :] = self.diag.transpose(0, 1)
        for d, band in enumerate(self.bands()[1:], start=1):
            if band is None or band.shape[1] == 0:
                continue
            H[:, t[d:], :, t[:-d], :] = band.transpose(0, 1)
            H[:, t[:-d], :, t[d:], :] = band.transpose(-1, -2).transpose(0, 1)
        return H.reshape(B, T * n, T * n)

    def solve(self, rhs: Tensor, damping: Tensor | float = 0.0,
              group: int | None = None, dense: bool | None = None,
              lapack: bool | None = None) -> Tensor:
        """x (B, T, n) with (H + damping·I) x = rhs (B, T, n); damping is (B,) or scalar.

        Small systems (`DENSE_MAX_WORK`; `dense` forces either way) are solved as one dense
        matrix. On the CPU (`lapack`: None = there, False forces the torch paths), blocks
        larger than `LAPACK_MIN_BLOCK` with bandwidth ≥ 1 go to `band_cholesky`. The
        torch paths group K = bandwidth frames per super-frame (a block-tridiagonal matrix):
        tiny blocks (≤ 16, the 3×3 joint chains) are solved by block cyclic reduction, others
        by the sequential block Cholesky. Blocks of `PENTADIAGONAL_MIN_BLOCK` or more with
        bandwidth 2 use the block-pentadiagonal Cholesky instead, which also skips the zero
        rows/columns of the second band (only body joints carry the velocity term). An
        explicit `group` forces the sequential block-tridiagonal path with K frames per
        super-frame. The dense and LAPACK paths give NaNs for a system that is not positive
        definite (the LM then rejects the step), the others garbage; none raises.
        """
        B, T, n, _ = self.diag.shape
        bw = self.bandwidth
        if dense is None:
            dense = group is None and self._small()
        if dense:
            return self._solve_dense(rhs, damping)
        if group is None and self._takes_lapack(lapack):
            return band_cholesky(self.diag, self.off1, self.off2, damping).solve(rhs)
        reduce = group is None and n * max(bw, 1) <= 16
        if group is None and bw == 2 and T >= 3 and n >= PENTADIAGONAL_MIN_BLOCK:
            return self._solve_pentadiagonal(rhs, damping)
        off_bands: list[Tensor] = []
        for band in self.bands()[1:]:
            if band is None:  # off1 missing while off2 is set
                raise ValueError("a BlockBanded with off2 needs off1 too")
            off_bands.append(band)
        if group is None:
            group = max(bw, 1) if reduce else bw
        K = max(group, bw, 1)
        M = -(-T // K)
        pad = M * K - T
        damping = torch.as_tensor(damping, dtype=self.diag.dtype, device=self.diag.device)
        eye = torch.eye(n, dtype=self.diag.dtype, device=self.diag.device)
        diag = self.diag + damping.reshape(-1, 1, 1, 1) * eye
        bands = [diag, *off_bands]
        if pad:  # padded frames get identity diagonals and no coupling, so their x is 0
            bands[0] = torch.cat((bands[0], eye.expand(B, pad, n, n)), dim=1)
            rhs = torch.nn.functional.pad(rhs, (0, 0, 0, pad))
        Tp = M * K
        # full[d][t] = H[t, t - d] for t in [0, Tp) (zero where t - d < 0).
        full = [bands[0]]
        for d, band in enumerate(bands[1:], start=1):
            f = diag.new_zeros(B, Tp, n, n)
            keep = max(min(band.shape[1], Tp - d), 0)
            f[:, d:d + keep] = band[:, :keep]
            full.append(f)
        D = diag.new_zeros(B, M, K, n, K, n)
        C = diag.new_zeros(B, M, K, n, K, n)  # C[:, i] = H[super i, super i-1] (i ≥ 1)
        for a in range(K):
            for b in range(K):
                d = a - b
                if 0 <= d <= bw:
                    blk = full[d][:, a::K]  # rows t = iK + a
                    D[:, :, a, :, b, :] = blk
                    if d > 0:
                        D[:, :, b, :, a, :] = blk.transpose(-1, -2)
                d_prev = K + a - b  # distance to frame (i-1)K + b
                if d_prev <= bw:
                    C[:, :, a, :, b, :] = full[d_prev][:, a::K]
        size = K * n
        D = D.reshape(B, M, size, size)
        C = C.reshape(B, M, size, size)
        solver = block_cyclic_reduction_solve if reduce else block_tridiagonal_solve
        x = solver(D, C[:, 1:], rhs.reshape(B, M, size))
        return x.reshape(B, Tp, n)[:, :T]

    def factor(self, damping: Tensor | float = 0.0) -> Callable[[Tensor], Tensor]:
        """rhs (B, T, n) ↦ (H + damping·I)⁻¹ rhs, for many right-hand sides (a preconditioner).

        Factored once where `solve` takes LAPACK's banded Cholesky; elsewhere each call solves
        anew.
        """
        if not self._small() and self._takes_lapack(None):
            return band_cholesky(self.diag, self.off1, self.off2, damping).solve
        return lambda rhs: self.solve(rhs, damping)

    def _small(self) -> bool:
        """Whether the system is cheaper as one dense matrix (`DENSE_MAX_WORK`)."""
        B, T, n, _ = self.diag.shape
        return B * (T * n) ** 3 <= DENSE_MAX_WORK

    def _takes_lapack(self, lapack: bool | None) -> bool:
        """Whether the banded (not dense) solve goes to LAPACK (`lapack`: None = on the CPU)."""
        T, n = self.diag.shape[1], self.diag.shape[-1]
        if lapack is None:
            lapack = self.diag.device.type == "cpu" and n > LAPACK_MIN_BLOCK
        return lapack and self.bandwidth >= 1 and T >= 2

    def _solve_dense(self, rhs: Tensor, damping: Tensor | float) -> Tensor:
        """`solve` through the dense (T·n)² matrix (NaN where it is not positive definite)."""
        B, T, n, _ = self.diag.shape
        H = self.to_dense()
        damping = torch.as_tensor(damping, dtype=H.dtype, device=H.device)
        H.diagonal(dim1=-2, dim2=-1).add_(damping.expand(B)[:, None])
        L, info = torch.linalg.cholesky_ex(H)
        x = torch.cholesky_solve(rhs.reshape(B, T * n, 1), L).reshape(B, T, n)
        return torch.where((info == 0)[:, None, None], x, torch.nan)

    def _solve_pentadiagonal(self, rhs: Tensor, damping: Tensor | float) -> Tensor:
        """`solve` for bandwidth 2.

        A second band given as its last m < n rows/columns is used as is; a full one is
        searched for the variables it touches, which are then ordered last.
        """
        assert self.off1 is not None and self.off2 is not None
        B, T, n, _ = self.diag.shape
        dtype, device = self.diag.dtype, self.diag.device
        damping = torch.as_tensor(damping, dtype=dtype, device=device).expand(B)
        m = self.off2.shape[-1]
        if 0 < m < n:
            return block_pentadiagonal_solve(self.diag, self.off1, self.off2, rhs, damping)
        touched = torch.zeros(n, dtype=torch.bool, device=device)
        if m:
            a = self.off2.abs()
            touched = (a.amax(dim=(0, 1, 2)) > 0) | (a.amax(dim=(0, 1, 3)) > 0)
        if not bool(touched.any()):  # no second band after all: block-tridiagonal
            eye = torch.eye(n, dtype=dtype, device=device)
            return block_tridiagonal_solve(self.diag + damping.reshape(-1, 1, 1, 1) * eye,
                                           self.off1, rhs)
        perm = torch.cat((torch.nonzero(~touched)[:, 0], torch.nonzero(touched)[:, 0]))
        tail = perm[n - int(touched.sum()):]
        x = block_pentadiagonal_solve(
            self.diag[:, :, perm][:, :, :, perm], self.off1[:, :, perm][:, :, :, perm],
            self.off2[:, :, tail][:, :, :, tail], rhs[:, :, perm], damping)
        out = torch.empty_like(x)
        out[:, :, perm] = x
        return out


@cache
def _blas_threads() -> ThreadpoolController:
    """The BLAS libraries' thread pools (scipy's OpenBLAS spins up one thread per core)."""
    return ThreadpoolController()


def band_cholesky(D: Tensor, E1: Tensor | None, E2: Tensor | None,
                  damping: Tensor | float = 0.0) -> BandCholesky:
    """LAPACK's banded Cholesky (?pbtrf) of H + λI, one factor per batch entry.

    D (B, T, n, n) = H[t, t]; E1 (B, T-1, n, n) = H[t+1, t]; E2 (B, T-2, m, m) = the last m
    rows and columns of H[t+2, t] (zero elsewhere); λ (B,) or scalar; CPU tensors. In
    frame-major order H has kd = max(2n − 1, 2n + max(a − b) over E2's nonzeros)
    sub-diagonals (3×3 joint blocks on the second band: 2n + 2). LAPACK's upper band storage
    ab[kd + c − r, r] = H[c, r] (c ≤ r) holds, in C order, row r of H's lower triangle:
    H[r, c] at flat r·kd + c + kd, so each block is copied in its own memory order through one
    strided view. D's upper triangle lands on the far band of the next row (kd ≥ 2n − 1
    keeps it clear of D's own entries): zeros go there first, and E1 and E2, written after,
    put their values.
    """
    B, T, n, _ = D.shape
    N = T * n
    kd = 2 * n - 1
    rows = cols = torch.zeros(0, dtype=torch.long)
    if E2 is not None and E2.shape[1] > 0:
        m = E2.shape[-1]
        rows, cols = torch.nonzero(E2.abs().reshape(-1, m, m).amax(0) > 0, as_tuple=True)
        if len(rows):
            kd = max(kd, 2 * n + int((rows - cols).max()))
    L = kd + 1
    ab = D.new_zeros(B, N * L)

    def band_view(frames: int, offset: int) -> Tensor:
        """(B, frames, n, n) view of ab: [t, a, b] is H[tn + a + offset, tn + b]."""
        return ab.as_strided((B, frames, n, n), (N * L, n * L, kd, 1), (offset + 1) * kd)

    band_view(T, 0).copy_(torch.tril(D))
    if E1 is not None:
        band_view(T - 1, n).copy_(E1)
    if len(rows):
        assert E2 is not None
        s = n - E2.shape[-1]
        t = torch.arange(T - 2)[:, None]
        # H[(t+2)n + s + row, tn + s + col]:
        flat = t * n * L + (2 * n + s + rows + 1) * kd + s + cols
        ab[:, flat.reshape(-1)] = E2[:, :, rows, cols].reshape(B, -1)
    lam = torch.as_tensor(damping, dtype=D.dtype).expand(B)
    ab.view(B, N, L)[:, :, kd] += lam[:, None]
    bands = ab.detach().numpy()  # not differentiable: the LM solves under no_grad anyway
    pbtrf = get_lapack_funcs("pbtrf", (bands,))
    factors: list[np.ndarray | None] = []
    with _blas_threads().limit(limits=torch.get_num_threads(), user_api="blas"):
        for i in range(B):
            factor, info = pbtrf(bands[i].reshape(N, L).T, lower=0, overwrite_ab=1)
            factors.append(factor if info == 0 else None)
    return BandCholesky(factors, T, n)


@dataclass
class BandCholesky:
    """`band_cholesky`'s factors (None where H + λI is not positive definite) and its shape."""

    factors: list[np.ndarray | None]
    T: int
    n: int

    def solve(self, rhs: Tensor) -> Tensor:
        """x (B, T, n) with (H + λI) x = rhs (B, T, n); NaN where there is no factor."""
        B, N = len(self.factors), self.T * self.n
        b_np = rhs.detach().reshape(B, N).numpy()
        x = np.full((B, N), np.nan, dtype=b_np.dtype)
        with _blas_threads().limit(limits=torch.get_num_threads(), user_api="blas"):
            for i, factor in enumerate(self.factors):
                if factor is not None:
                    pbtrs = get_lapack_funcs("pbtrs", (factor,))
                    x[i], _ = pbtrs(factor, b_np[i], lower=0)
        return torch.from_numpy(x).reshape(B, self.T, self.n)


def block_jacobi_pcg(H: BlockBanded, rhs: Tensor, damping: Tensor | float,
                     groups: list[slice], rtol: float, max_iters: int) -> tuple[Tensor, Tensor]:
    """(H + λI) x = rhs (B, T, n) by conjugate gradients, preconditioned block-Jacobi by group.

    The preconditioner is the exact banded solve of H + λI restricted to each group of
    variables (`groups`: ranges partitioning each frame's n variables), the couplings
    between groups left out; each group is factored once. Where those couplings are weak (the
    hands' reprojection terms against the body's), a step or two of CG gives the whole
    solution for a fraction of the whole band's factorization. Stops per batch entry when the
    preconditioned residual norm √(rᵀM⁻¹r) falls to `rtol` of its start, or after
    `max_iters`. Returns x and its residual rhs − (H + λI)x (as CG updates it: no extra
    mat-vec), both NaN where a group's system is not positive definite.
    """
    B = rhs.shape[0]
    lam = torch.as_tensor(damping, dtype=rhs.dtype, device=rhs.device).expand(B)
    solvers = [(group, H.restrict(group).factor(lam)) for group in groups]

    def precondition(r: Tensor) -> Tensor:
        z = torch.empty_like(r)
        for group, solve in solvers:
            z[:, :, group] = solve(r[:, :, group].contiguous()).to(r.device)
        return z

    def dot(a: Tensor, b: Tensor) -> Tensor:
        return (a * b).reshape(B, -1).sum(-1)

    x = torch.zeros_like(rhs)
    r = rhs.clone()
    z = precondition(r)
    p = z.clone()
    rz = dot(r, z)
    stop = (rtol * rtol) * rz
    active = rz > stop
    for _ in range(max_iters):
        if not bool(active.any()):
            break
        on = active[:, None, None]
        Ap = H.matvec(p) + lam[:, None, None] * p
        alpha = (rz / dot(p, Ap))[:, None, None]
        x = torch.where(on, x + alpha * p, x)  # finished entries keep theirs
        r = torch.where(on, r - alpha * Ap, r)
        z = precondition(r)
        rz_next = dot(r, z)
        p = torch.where(on, z + (rz_next / rz)[:, None, None] * p, p)
        rz = torch.where(active, rz_next, rz)
        active = active & (rz_next > stop)
    ok = torch.isfinite(stop)[:, None, None]
    return torch.where(ok, x, torch.nan), torch.where(ok, r, torch.nan)


def _cholesky(A: Tensor) -> Tensor:
    """L with A = LLᵀ, batched; garbage rather than an error where A is not positive definite."""
    if A.shape[-1] >= UPPER_CHOLESKY_MIN:
        return torch.linalg.cholesky_ex(A, upper=True)[0].mT
    return torch.linalg.cholesky_ex(A)[0]


def block_pentadiagonal_solve(D: Tensor, E1: Tensor, E2: Tensor, rhs: Tensor,
                              damping: Tensor | None = None) -> Tensor:
    """Solve a symmetric positive definite block-pentadiagonal system by block Cholesky.

    D (B, T, n, n) = H[t, t]; E1 (B, T-1, n, n) = H[t+1, t]; E2 (B, T-2, m, m) = the last m
    rows and columns of H[t+2, t], whose other entries are zero; rhs (B, T, n); damping (B,)
    adds λ·I to every diagonal block (frame by frame: no second copy of D). L has blocks
    L[t, t], L[t, t-1] and L[t, t-2] (zero outside its last m × m, like E2), so the second
    band costs O(m³) per frame instead of O(n³); about half the flops of grouping two frames
    into one block-tridiagonal super-frame.
    """
    B, T, n, _ = D.shape
    m = E2.shape[-1]
    s = n - m
    solve_tri = torch.linalg.solve_triangular
    # Per-frame views made once: at T = 128 per-kernel overhead is a large part of the solve.
    Ds = D.unbind(1)
    E1s = E1.unbind(1)
    E2s = E2.unbind(1)
    lam_eye = None if damping is None else (
        damping.reshape(-1, 1, 1) * torch.eye(n, dtype=D.dtype, device=D.device))

    def diag(t: int) -> Tensor:
        return Ds[t] if lam_eye is None else Ds[t] + lam_eye

    Ls = [_cholesky(diag(0))]
    tails = [Ls[0][:, s:, s:].mT]  # tails[t] = last m × m of L[t, t], transposed
    L1: list[Tensor] = [D.new_zeros(0)]   # L1[t] = L[t, t-1]
    L1t: list[Tensor] = [D.new_zeros(0)]  # its last m columns, transposed
    L2: list[Tensor] = [D.new_zeros(0)] * 2  # L2[t] = last m × m of L[t, t-2]
    for t in range(1, T):
        A = E1s[t - 1]
        if t >= 2:
            L20 = solve_tri(tails[t - 2], E2s[t - 2], upper=True, left=False)
            L2.append(L20)
            A = A.clone()
            A[:, s:].baddbmm_(L20, L1t[t - 1], alpha=-1.0)
        L10 = solve_tri(Ls[t - 1].mT, A, upper=True, left=False)
        L1.append(L10)
        L1t.append(L10[:, :, s:].mT)
        Dt = torch.baddbmm(diag(t), L10, L10.mT, alpha=-1.0)
        if t >= 2:
            Dt[:, s:, s:].baddbmm_(L20, L20.mT, alpha=-1.0)
        Lt = _cholesky(Dt)
        Ls.append(Lt)
        tails.append(Lt[:, s:, s:].mT)
    b = rhs[..., None].unbind(1)
    ys: list[Tensor] = []
    for t in range(T):
        r = b[t]
        if t >= 1:
            r = torch.baddbmm(r, L1[t], ys[t - 1], alpha=-1.0)
        if t >= 2:
            r[:, s:].baddbmm_(L2[t], ys[t - 2][:, s:], alpha=-1.0)
        ys.append(solve_tri(Ls[t], r, upper=False))
    xs: list[Tensor] = [D.new_zeros(0)] * T
    for t in range(T - 1, -1, -1):
        r = ys[t]
        if t + 1 < T:
            r = torch.baddbmm(r, L1[t + 1].mT, xs[t + 1], alpha=-1.0)
        if t + 2 < T:
            r[:, s:].baddbmm_(L2[t + 2].mT, xs[t + 2][:, s:], alpha=-1.0)
        xs[t] = solve_tri(Ls[t].mT, r, upper=True)
    return torch.stack(xs, dim=1)[..., 0]


def block_tridiagonal_solve(D: Tensor, C: Tensor, rhs: Tensor) -> Tensor:
    """Solve a symmetric positive definite block-tridiagonal system by block Cholesky.

    D (B, M, b, b) diagonal blocks, C (B, M-1, b, b) with C[i] = H[i+1, i], rhs (B, M, b).
    Factor H = L Lᵀ with L[i, i] = chol(D[i] − W[i] W[i]ᵀ), W[i] = C[i-1] L[i-1, i-1]⁻ᵀ,
    then forward and back substitution; O(M·b³) work, one short loop over M.
    """
    solve_tri = torch.linalg.solve_triangular
    Ds = D.unbind(1)
    Cs = C.unbind(1)
    rs = rhs[..., None].unbind(1)
    Ls: list[Tensor] = []
    Ws: list[Tensor] = []
    ys: list[Tensor] = []
    L = _cholesky(Ds[0])
    Ls.append(L)
    ys.append(solve_tri(L, rs[0], upper=False))
    for i in range(1, len(Ds)):
        W = solve_tri(Ls[-1].transpose(-1, -2), Cs[i - 1], upper=True, left=False)
        L = _cholesky(torch.baddbmm(Ds[i], W, W.transpose(-1, -2), alpha=-1.0))
        y = solve_tri(L, torch.baddbmm(rs[i], W, ys[-1], alpha=-1.0), upper=False)
        Ls.append(L)
        Ws.append(W)
        ys.append(y)
    xs = [solve_tri(Ls[-1].transpose(-1, -2), ys[-1], upper=True)]
    for i in range(len(Ds) - 2, -1, -1):
        r = torch.baddbmm(ys[i], Ws[i].transpose(-1, -2), xs[-1], alpha=-1.0)
        xs.append(solve_tri(Ls[i].transpose(-1, -2), r, upper=True))
    return torch.stack(xs[::-1], dim=1)[..., 0]


def _pad_frames(x: Tensor, front: int, back: int) -> Tensor:
    """Zero-pad dim 1 of a (B, M, b, k) tensor."""
    return torch.nn.functional.pad(x, (0, 0, 0, 0, front, back))


def block_cyclic_reduction_solve(D: Tensor, C: Tensor, rhs: Tensor) -> Tensor:
    """Same system as `block_tridiagonal_solve`, by block cyclic reduction.

    Eliminating every odd block in parallel leaves a block-tridiagonal system on the even
    blocks, half the size; recursing gives log₂M levels of batched kernels instead of M
    sequential steps. It does ~4× the flops of the sequential factorization, which is the right
    trade for tiny blocks (3×3 joint chains), where per-kernel overhead dominates.
    """
    return _bcr(D, C, rhs[..., None])[..., 0]


def _bcr(D: Tensor, C: Tensor, r: Tensor) -> Tensor:
    B, M, b, _ = D.shape
    if M == 1:
        L, _ = torch.linalg.cholesky_ex(D[:, 0])
        return torch.cholesky_solve(r[:, 0], L)[:, None]
    mo, me = M // 2, (M + 1) // 2
    # Odd block o couples to o−1 through C[o−1] and to o+1 through C[o]ᵀ (absent for o = M−1).
    Cl = C[:, 0::2][:, :mo]
    Cr = C[:, 1::2]
    if Cr.shape[1] < mo:
        Cr = _pad_frames(Cr, 0, mo - Cr.shape[1])
    L, _ = torch.linalg.cholesky_ex(D[:, 1::2])
    X = torch.cholesky_solve(torch.cat((Cl, Cr.transpose(-1, -2), r[:, 1::2]), dim=-1), L)
    P, Q, s = X[..., :b], X[..., b:2 * b], X[..., 2 * b:]
    # Schur complement onto the even blocks: odd slot k feeds even slots k (via Cl) and k+1.
    U = Cl.transpose(-1, -2) @ torch.cat((P, s), dim=-1)  # into even slot k
    V = Cr @ torch.cat((P, Q, s), dim=-1)  # into even slot k+1
    D_even = D[:, 0::2] - _pad_frames(U[..., :b], 0, me - mo) \
        - _pad_frames(V[:, :me - 1, :, b:2 * b], 1, 0)
    r_even = r[:, 0::2] - _pad_frames(U[..., b:], 0, me - mo) \
        - _pad_frames(V[:, :me - 1, :, 2 * b:], 1, 0)
    x_even = _bcr(D_even, -V[:, :me - 1, :, :b], r_even)
    x_next = _pad_frames(x_even[:, 1:], 0, mo - (me - 1))
    x_odd = s - P @ x_even[:, :mo] - Q @ x_next
    x = torch.empty(B, M, b, r.shape[-1], dtype=D.dtype, device=D.device)
    x[:, 0::2] = x_even
    x[:, 1::2] = x_odd
    return x
