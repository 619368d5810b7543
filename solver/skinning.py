"""Linear blend skinning, as Blender's Armature modifier does it with vertex groups (issue 14).

Blender's armature deform (``armature_deform.cc``, vertex groups on, envelopes, preserve volume and
B-bones off) moves each vertex ``x`` (in the armature's space) to::

    x + sum_b w_b (M_b x - x) / contrib     when contrib = sum_b w_b > 0.0001, else x unchanged,

over the vertex's groups that name a deforming bone (a weight of 0 does not count), with
``M_b = pose_matrix_b @ inverse(rest_matrix_b)``. Since the normalised weights ``w_b / contrib`` sum
to 1, that is ``sum_b (w_b / contrib) M_b x``: the vertex goes through the weighted sum of its bones'
matrices. Any space change around it (object -> armature space and back, the world matrix, an origin
shift) folds into the bone matrices: ``skin`` takes matrices from the rest coordinates' space to the
output's.

:class:`SkinningWeights` holds the per-job part (the normalised weights as a vertex x bone CSR
matrix cut into row blocks, the vertices nothing moves); :func:`skin` the per-frame part, block by
block of :data:`SKIN_ROWS` vertices so that the working set stays in the CPU cache and the cost per
vertex does not grow with the mesh.
"""
from __future__ import annotations

import numpy as np

from .errors import MeshError
from .workers import in_parallel

#: Blender's threshold on a vertex's summed weight (``contrib > 0.0001f``)
MIN_CONTRIBUTION = 1e-4

#: vertices per block of :func:`skin`: the block's blended matrices ``(rows, 12)`` float64 (~200 KB)
#: and its rows of the input and output stay in the CPU cache
SKIN_ROWS = 2048


try:  # scipy's CSR x dense kernel, called without the per-call checks and result allocation of
    # ``csr @ dense`` (a block of 2048 rows takes ~50 microseconds; the wrapper adds ~15 and fresh
    # memory); the public product is the fallback should a scipy release move it
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = None


class SkinningWeights:
    """Normalised skinning weights of ``n_vertices`` vertices over ``n_bones`` bones.

    ``vertices``, ``bones``, ``weights`` ``(e,)``: one entry per (vertex, vertex group) weight;
    ``bones[j] < 0`` marks a group that names no deforming bone (ignored, as Blender ignores it);
    weights of 0 are ignored; entries of the same vertex and bone add up. A vertex whose weights of
    deforming bones sum to at most :data:`MIN_CONTRIBUTION` is not moved (``unmoved``).

    Attributes: ``n``, ``n_bones``, ``nnz``, ``unmoved`` ``(u,)`` int64 (sorted vertex indices),
    ``rows`` (vertices a block), ``blocks``: a list of ``(start, stop, indptr, indices, data)``, the
    CSR arrays of the ``(stop - start, n_bones)`` rows of the normalised weights (float32, as
    Blender's; ``indptr`` relative to the block; the rows of unmoved vertices are empty).
    """

    def __init__(self, n_vertices: int, vertices, bones, weights, n_bones: int, rows: int = SKIN_ROWS):
        import scipy.sparse as sp
        self.n, self.n_bones = int(n_vertices), int(n_bones)
        v = np.asarray(vertices, dtype=np.int64).ravel()
        b = np.asarray(bones, dtype=np.int64).ravel()
        w = np.asarray(weights, dtype=np.float64).ravel()
        if not (len(v) == len(b) == len(w)):
            raise MeshError("vertices, bones and weights must have the same length")
        if len(v) and (v.min() < 0 or v.max() >= self.n or b.max() >= self.n_bones):
            raise MeshError("a vertex or bone index is out of range")
        keep = (b >= 0) & (w != 0.0)
        v, b, w = v[keep], b[keep], w[keep]
        contrib = np.bincount(v, weights=w, minlength=self.n)
        moved = contrib > MIN_CONTRIBUTION
        self.unmoved = np.flatnonzero(~moved)
        keep = moved[v]
        v, b, w = v[keep], b[keep], w[keep] / contrib[v[keep]]
        # (scipy's COO -> CSR is a linear counting sort; duplicates stay, the product adds them)
        W = sp.coo_matrix((w.astype(np.float32), (v, b)), shape=(self.n, max(self.n_bones, 1))).tocsr()
        self.nnz = int(W.nnz)
        self.rows = int(rows)
        ip = W.indptr
        self.blocks = []
        for a in range(0, self.n, self.rows):
            e = min(a + self.rows, self.n)
            s0, s1 = int(ip[a]), int(ip[e])
            self.blocks.append((a, e, ip[a:e + 1] - ip[a], W.indices[s0:s1], W.data[s0:s1]))


#: fewest blocks for which :func:`skin` works on two threads (the sparse products and numpy's
#: component products release the GIL; measured: at 22,000 vertices (11 blocks) two threads cost
#: more than one -- 46 vs 39 ns a vertex -- at 700,000 less, 32 vs 38)
THREAD_BLOCKS = 32


def _skin_blocks(blocks, n_bones, rest, Bflat, offset, out):
    """Skin ``blocks`` (of :class:`SkinningWeights`) of ``rest`` (float32) into ``out`` (float64):
    blended ``[t | R]`` rows of 12 per vertex, float32 (relative to ``offset``, added in float64).
    The blended rows are turned into 12 contiguous component rows and ``R x + t`` is made from
    them component by component (2,048 vertices: 27 ns a vertex, against 35 with an ``einsum`` on
    the (r, 3, 3) view, whose 3-long inner loops dominate)."""
    import scipy.sparse as sp
    rows = max((b - a for a, b, *_ in blocks), default=0)
    M = np.empty((rows, 12), dtype=np.float32)
    Mt = np.empty((12, rows), dtype=np.float32)
    Xt = np.empty((3, rows), dtype=np.float32)
    Ot = np.empty((3, rows), dtype=np.float32)
    T = np.empty(rows, dtype=np.float32)
    flat = Bflat.reshape(-1)
    for a, b, ip, ix, data in blocks:
        r = b - a
        m = M[:r]
        if _csr_matvecs is not None:
            m.fill(0.0)
            _csr_matvecs(r, n_bones, 12, ip, ix, data, flat, m.reshape(-1))
        else:  # pragma: no cover
            m[...] = sp.csr_matrix((data, ix, ip), shape=(r, n_bones)) @ Bflat
        mt, xt, ot, t = Mt[:, :r], Xt[:, :r], Ot[:, :r], T[:r]
        np.copyto(mt, m.T)
        np.copyto(xt, rest[a:b].T, casting="same_kind")  # float32 (a float64 rest is rounded)
        # component rows: mt[i] = t_i, mt[3 + 3 j + i] = R[i, j]; o_i = sum_j R[i, j] x_j + t_i
        for i in range(3):
            oi = ot[i]
            np.multiply(mt[3 + i], xt[0], out=oi)
            np.multiply(mt[6 + i], xt[1], out=t)
            oi += t
            np.multiply(mt[9 + i], xt[2], out=t)
            oi += t
            oi += mt[i]
        np.add(ot.T, offset, out=out[a:b])


def skin(rest: np.ndarray, weights: SkinningWeights, bone_matrices: np.ndarray, out: np.ndarray,
         rest_matrix=None) -> np.ndarray:
    """Deform ``rest`` ``(n, 3)`` (float32, as Blender stores it; or float64) into ``out`` ``(n, 3)``
    float64 (written in place, returned): vertex ``i`` goes to ``sum_b w_ib B_b [x_i; 1]`` with
    ``B_b`` = ``bone_matrices`` ``(n_bones, 4, 4)`` (affine; only the top three rows are used) and
    ``w`` the normalised weights of ``weights``; the unmoved vertices go through ``rest_matrix``
    ``(4, 4)`` (None: the identity, they keep their rest coordinates).

    Computed in float32 like Blender's Armature modifier, relative to the mean of the bones'
    translations (added back in float64, so a mesh far from the origin keeps its precision), block
    by block of ``weights.rows`` vertices (the work per vertex does not grow with ``n``), the
    blocks in two halves on two threads when there are at least :data:`THREAD_BLOCKS` of them
    (``workers.in_parallel``)."""
    B = np.asarray(bone_matrices, dtype=np.float64)
    if B.shape != (weights.n_bones, 4, 4):
        raise MeshError(f"bone_matrices must be ({weights.n_bones}, 4, 4), got {B.shape}")
    if rest.shape != (weights.n, 3) or out.shape != (weights.n, 3):
        raise MeshError("rest and out must be (n, 3) for the weights' n vertices")
    offset = B[:, :3, 3].mean(axis=0) if len(B) else np.zeros(3)
    # a row of 12 per bone: the translation (less the offset), then the columns of R
    Bflat = np.zeros((max(len(B), 1), 12), dtype=np.float32)
    if len(B):
        Bflat[:, :3] = B[:, :3, 3] - offset
        Bflat[:, 3:] = B[:, :3, :3].transpose(0, 2, 1).reshape(len(B), 9)
    nb = Bflat.shape[0]
    blocks = weights.blocks
    halves = (blocks[len(blocks) // 2:], blocks[:len(blocks) // 2])
    in_parallel(lambda i: _skin_blocks(halves[i], nb, rest, Bflat, offset, out), 2,
                threads=len(blocks) >= THREAD_BLOCKS)
    if len(weights.unmoved):
        R = np.eye(4) if rest_matrix is None else np.asarray(rest_matrix, dtype=np.float64)
        u = weights.unmoved
        out[u] = rest[u] @ R[:3, :3].T + R[:3, 3]
    return out
