"""Self-transfer with per-triangle operators on the posed frames (animation editing, thesis ch. 4).

:class:`FramedTransferSolver` is a :class:`~.transfer.TransferSolver` whose source is the target's
own reference mesh with the identity correspondence. For posed vertices ``X_y`` the goal gradient
of triangle t at frame y is

    ``S_t(y) = frame(X_y)_t @ K_t(y)``          (frame = [x2-x1, x3-x1, x4-x1], (3, 3))

with ``K_t = V_t^-1`` (plain self-transfer, the fast precomputed sparse right-hand side of
``transfer()``) for every triangle except an optional subset, whose ``K_t(y)`` the caller gives per
frame (for example ``V_t^-1 E_t(y)``: the frame's gradient followed by a time-varying edit). The
matrix never changes, so one factorization serves every frame and every edit blend.

Added for editing/ (a new file, so transfer.py stays the solver engineer's); it relies on the
private right-hand-side layout of ``_TransferSystem`` (rows ``t * nj + j``, columns ``frame * 3 +
axis``), which ``tests/test_editing_core.py`` checks against the public ``solve()``.
"""
import time

import numpy as np

from .errors import MeshError
from .gradients import cross, scaled_normals
from .transfer import FRAME_BATCH, TransferSolver


_XYZ = np.dtype((np.void, 24))  # one (x, y, z) float64 triple as a single element


def _swap_frames_vertices(A, out=None):
    """(a, b, 3) float64 -> (b, a, 3) copy (into ``out``, C-contiguous, when given); moving whole
    xyz triples (void elements) is about twice as fast as numpy's transpose copy with its
    3-element inner loop."""
    A = np.ascontiguousarray(A)
    a, b = A.shape[0], A.shape[1]
    if out is None:
        out = np.empty((b, a, 3))
    out.view(_XYZ)[..., 0] = A.view(_XYZ)[..., 0].T
    return out


class FramedTransferSolver(TransferSolver):
    """``FramedTransferSolver(vertices (n,3), triangles (m,3), target_frames=None, backend="auto")``.

    Identity pairs, source = ``vertices``. ``target_frames`` (m, 3, 3) optional per-triangle
    reference frames (editing's ``R = E V``). ``subset`` (s,) int64: triangles whose operator is
    given per frame to :meth:`solve_framed`.
    """

    def __init__(self, vertices, triangles, *, target_frames=None, subset=None, backend="auto", **kw):
        super().__init__(vertices, triangles, None, source_vertices=vertices, source_triangles=triangles,
                         target_frames=target_frames, backend=backend, **kw)
        t0 = time.perf_counter()
        self._prepare_source_rhs()
        sub = np.zeros(0, dtype=np.int64) if subset is None else np.unique(np.asarray(subset, dtype=np.int64))
        if len(sub) and (sub.min() < 0 or sub.max() >= self.m):
            raise MeshError(f"subset names triangle {int(sub.max())}, but the mesh has {self.m} triangles")
        self.subset = sub
        nj = self._nj
        rows = (sub[:, None] * nj + np.arange(nj)[None, :]).reshape(-1)
        self._At_sub = self._At_f.tocsc()[:, rows].tocsr() if len(sub) else None  # (Nf, s*nj)
        # Plain operator of the subset (K = V^-1, as the precomputed B1/B2 use), times P.
        from .gradients import invert_frames, triangle_frames
        inv_s, _ = invert_frames(triangle_frames(self.source_vertices, self.source_triangles)[sub])
        self._P_sub = np.ascontiguousarray(self._P[sub])
        self._plain_KP_sub = np.matmul(inv_s, self._P_sub)
        # Fourth-vertex (normal) columns: the goal's in-plane part S U = frame(X) V^-1 U has a zero
        # third row wherever the projection U lies in the source triangle's own plane, i.e. wherever
        # the reference frame is the mesh's own (every triangle when target_frames is None; the
        # unedited ones otherwise). Only the others need the posed normals. Decided per triangle
        # from the frames themselves: a mesh-wide magnitude threshold would drop needed columns as
        # soon as one sliver triangle inflates the scale.
        own = triangle_frames(self.target_vertices, self.target_triangles)
        differs = np.any(self._frames[:, :, :2] != own[:, :, :2], axis=(1, 2)) & self.ok_triangles
        self._normal_tris = np.nonzero(differs)[0]
        self._B2n = self._B2.tocsc()[:, self._normal_tris].tocsr()
        # Subset triangles without weight (degenerate) contribute nothing.
        w = np.zeros(self.m)
        w[self.pairs[:, 1]] = 1.0
        self._sub_weight = w[sub]
        self._zero_b0 = not np.any(self._b0)
        self.timings["framed_setup"] = time.perf_counter() - t0

    @property
    def projections(self):
        """(m, 3, nj) per-triangle projection P (the in-plane basis U for the reduced system)."""
        return self._P

    def solve_framed(self, frames, operators=None, progress=None, check=True):
        """Vertices (k, n, 3) for posed frames (k, n, 3) (the mesh's own animation).

        operators: None (plain self-transfer, like ``transfer()``), or a callable
        ``operators(start, stop) -> (stop - start, s, 3, 3)`` giving ``K_t(y)`` for the subset
        triangles of frames ``start..stop-1``. Without user pins the result is NOT placed: each
        connected component is right up to a translation (its internal pin vertex stays at the
        reference); the caller places it. ``progress(fraction, message)`` may raise to cancel.
        ``check=False`` skips the finiteness check of ``frames`` (the caller has done it).
        """
        X = np.asarray(frames, dtype=np.float64)
        single = X.ndim == 2
        X = X[None] if single else X
        n = self.n
        if X.ndim != 3 or X.shape[1:] != (n, 3):
            raise MeshError(f"frames must have shape (k, {n}, 3), got {np.shape(frames)}")
        if check and not np.isfinite(X).all():
            raise MeshError("frames contain non-finite coordinates")
        X = np.ascontiguousarray(X)
        Y = np.empty(X.shape)
        for start in range(0, len(X), FRAME_BATCH):
            Xb = _swap_frames_vertices(X[start:start + FRAME_BATCH])  # vertex-major (n, kb, 3)
            kb = Xb.shape[1]
            t0 = time.perf_counter()
            b = self._framed_rhs(Xb, operators, start)
            self.timings["rhs"] = self.timings.get("rhs", 0.0) + time.perf_counter() - t0
            if len(self.user_pinned):
                Y[start:start + kb] = self._solve_rhs(b, kb, None, None, None)
            else:
                _swap_frames_vertices(self._solve_unplaced(b, kb).reshape(n, kb, 3), out=Y[start:start + kb])
            if progress is not None:
                progress(min(1.0, (start + kb) / len(X)), f"solved frame {start + kb} of {len(X)}")
        return Y[0] if single else Y

    def _framed_rhs(self, Xb, operators, start):
        """Right-hand sides (Nf, 3 kb) of the vertex-major frames Xb (n, kb, 3) starting at frame
        index ``start``: the precomputed plain self-transfer part, the posed normals of the
        triangles whose frames differ from the mesh's, and the subset's per-frame operators."""
        F, sub, nj = self.target_triangles, self.subset, self._nj
        kb = Xb.shape[1]
        b = self._B1 @ Xb.reshape(Xb.shape[0], 3 * kb)
        if not self._zero_b0:
            b += np.tile(self._b0, (1, kb))
        if len(self._normal_tris):
            Fn = F[self._normal_tris]
            v1 = Xb[Fn[:, 0]]
            Nn = scaled_normals(cross(Xb[Fn[:, 1]] - v1, Xb[Fn[:, 2]] - v1))
            b += self._B2n @ Nn.reshape(len(Fn), 3 * kb)
        if operators is None or not len(sub):
            return b
        K = np.asarray(operators(start, start + kb), dtype=np.float64)
        if K.shape != (kb, len(sub), 3, 3):
            raise MeshError(f"operators must have shape ({kb}, {len(sub)}, 3, 3), got {K.shape}")
        dKP = np.matmul(K, self._P_sub) - self._plain_KP_sub[None]  # (kb, s, 3, nj)
        dKP *= self._sub_weight[None, :, None, None]
        G = np.ascontiguousarray(dKP.transpose(1, 2, 3, 0))[..., None]  # (s, 3, nj, kb, 1)
        # frame(X_y) of the subset triangles, columns e1, e2, n4, each (s, kb, 3):
        # dc[s, j, k, a] = sum_b frame[s, k, a, b] dKP[k, s, b, j]
        Fs = F[sub]
        s1 = Xb[Fs[:, 0]]
        d1, d2 = Xb[Fs[:, 1]] - s1, Xb[Fs[:, 2]] - s1
        n4 = scaled_normals(cross(d1, d2))
        dc = d1[:, None] * G[:, 0]
        dc += d2[:, None] * G[:, 1]
        dc += n4[:, None] * G[:, 2]  # (s, nj, kb, 3)
        return b + self._At_sub @ dc.reshape(len(sub) * nj, kb * 3)
