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

#: Blender's threshold on a vertex's summed weight (``contrib > 0.0001f``)
MIN_CONTRIBUTION = 1e-4

#: vertices per block of :func:`skin`: the block's blended matrices ``(rows, 12)`` float64 (~200 KB)
#: and its rows of the input and output stay in the CPU cache
SKIN_ROWS = 2048


class SkinningWeights:
    """Normalised skinning weights of ``n_vertices`` vertices over ``n_bones`` bones.

    ``vertices``, ``bones``, ``weights`` ``(e,)``: one entry per (vertex, vertex group) weight;
    ``bones[j] < 0`` marks a group that names no deforming bone (ignored, as Blender ignores it);
    weights of 0 are ignored; entries of the same vertex and bone add up. A vertex whose weights of
    deforming bones sum to at most :data:`MIN_CONTRIBUTION` is not moved (``unmoved``).

    Attributes: ``n``, ``n_bones``, ``unmoved`` ``(u,)`` int64 (sorted vertex indices), ``blocks``: a
    list of ``(start, stop, csr)`` with ``csr`` the ``(stop - start, n_bones)`` rows of the
    normalised weights (a ``scipy.sparse.csr_matrix``; the rows of unmoved vertices are empty).
    """

    def __init__(self, n_vertices: int, vertices, bones, weights, n_bones: int, rows: int = SKIN_ROWS):
        import scipy.sparse as sp
        self.n, self.n_bones = int(n_vertices), int(n_bones)
        v = np.asarray(vertices, dtype=np.int64).ravel()
        b = np.asarray(bones, dtype=np.int64).ravel()
        w = np.asarray(weights, dtype=np.float64).ravel()
        if not (len(v) == len(b) == len(w)):
            raise ValueError("vertices, bones and weights must have the same length")
        if len(v) and (v.min() < 0 or v.max() >= self.n or b.max() >= self.n_bones):
            raise ValueError("a vertex or bone index is out of range")
        keep = (b >= 0) & (w != 0.0)
        v, b, w = v[keep], b[keep], w[keep]
        contrib = np.bincount(v, weights=w, minlength=self.n)
        moved = contrib > MIN_CONTRIBUTION
        self.unmoved = np.flatnonzero(~moved)
        keep = moved[v]
        v, b, w = v[keep], b[keep], w[keep] / contrib[v[keep]]
        W = sp.csr_matrix((w, (v, b)), shape=(self.n, self.n_bones))
        W.sum_duplicates()
        self.rows = int(rows)
        self.blocks = [(a, min(a + self.rows, self.n), W[a:a + self.rows]) for a in range(0, self.n, self.rows)]
        self.nnz = int(W.nnz)


#: fewest blocks for which :func:`skin` works on two threads (the sparse products and ``einsum``
#: release the GIL; a thread costs ~0.1 ms to start, a block ~0.1 ms to skin)
THREAD_BLOCKS = 8


def _skin_blocks(blocks, rest, Bflat, out):
    for a, b, W in blocks:
        M = W @ Bflat  # (rows, 12): each vertex's weighted sum of its bones' [t | R] columns
        o = out[a:b]
        # (rows, 3, 3) view of the blended R (M3[v, j, i] = R[i, j]): o_i = sum_j x_j R[i, j]
        np.einsum("rj,rji->ri", rest[a:b], M[:, 3:].reshape(-1, 3, 3), out=o)
        o += M[:, :3]


def skin(rest: np.ndarray, weights: SkinningWeights, bone_matrices: np.ndarray, out: np.ndarray,
         rest_matrix=None) -> np.ndarray:
    """Deform ``rest`` ``(n, 3)`` float64 into ``out`` ``(n, 3)`` float64 (written in place,
    returned): vertex ``i`` goes to ``sum_b w_ib B_b [x_i; 1]`` with ``B_b`` = ``bone_matrices``
    ``(n_bones, 4, 4)`` (affine; only the top three rows are used) and ``w`` the normalised weights
    of ``weights``; the unmoved vertices go through ``rest_matrix`` ``(4, 4)`` (None: the identity,
    they keep their rest coordinates). Block by block of ``weights.rows`` vertices (the work per
    vertex does not grow with ``n``), the blocks in two halves on two threads when there are at
    least :data:`THREAD_BLOCKS` of them."""
    import threading
    B = np.asarray(bone_matrices, dtype=np.float64)
    if B.shape != (weights.n_bones, 4, 4):
        raise ValueError(f"bone_matrices must be ({weights.n_bones}, 4, 4), got {B.shape}")
    if rest.shape != (weights.n, 3) or out.shape != (weights.n, 3) or rest.dtype != np.float64:
        raise ValueError("rest and out must be (n, 3) float64 for the weights' n vertices")
    # a row of 12 per bone: the translation, then the columns of R ([t | R^T] flattened)
    Bflat = np.concatenate([B[:, :3, 3], B[:, :3, :3].transpose(0, 2, 1).reshape(len(B), 9)], axis=1)
    blocks = weights.blocks
    if len(blocks) >= THREAD_BLOCKS:
        half = len(blocks) // 2
        failed = []

        def other():
            try:
                _skin_blocks(blocks[half:], rest, Bflat, out)
            except BaseException as exc:  # (raised again on the caller's thread)
                failed.append(exc)
        worker = threading.Thread(target=other, name="skinning", daemon=True)
        worker.start()
        try:
            _skin_blocks(blocks[:half], rest, Bflat, out)
        finally:
            worker.join()
        if failed:
            raise failed[0]
    else:
        _skin_blocks(blocks, rest, Bflat, out)
    if len(weights.unmoved):
        R = np.eye(4) if rest_matrix is None else np.asarray(rest_matrix, dtype=np.float64)
        u = weights.unmoved
        out[u] = rest[u] @ R[:3, :3].T + R[:3, 3]
    return out
