"""Triangle pairing by centroid distance and normal compatibility (thesis section 3.2).

Both meshes must already be in a common frame (one of them fitted onto the other).
A source triangle s and a target triangle t are compatible when their centroids are
closer than the threshold and their unit normals make an angle below
``max_normal_angle_deg`` (a zero normal, i.e. a triangle collapsed by the fit, skips the
normal test). Each target triangle gets its nearest compatible source triangle and each
source triangle its nearest compatible target triangle; the union is returned
(many-to-many).
"""

import numpy as np
from scipy.spatial import cKDTree

from .errors import CorrespondenceError
from ..solver.mesh import bounding_box_diagonal, sorted_unique, triangle_normals
from .geometry import as_mesh

__all__ = ["pair_triangles", "pair_centroids", "nearest_compatible"]

_BLOCK = 1 << 21      # (point, neighbour) entries per query block


def nearest_compatible(P, NP, Q, NQ, radius, cos_min, tree=None, k=4, workers=1):
    """For each point P[i] (normal NP[i]) the index of the nearest Q[j] with
    ``|P[i]-Q[j]| < radius`` and ``dot(NP[i], NQ[j]) > cos_min`` (or a zero normal).

    P: (p, 3), NP: (p, 3), Q: (q, 3), NQ: (q, 3). Returns (p,) int64, -1 for none.
    tree: optional cKDTree of Q; workers: threads of its queries (-1: all cores).
    """
    p = P.shape[0]
    q = Q.shape[0]
    out = np.full(p, -1, dtype=np.int64)
    if p == 0 or q == 0 or not radius > 0:
        return out
    if tree is None:
        tree = cKDTree(Q)
    zp = ~np.any(NP != 0, axis=1)
    zq = ~np.any(NQ != 0, axis=1)
    pending = np.arange(p)
    kk = min(k, q)
    while pending.size:
        more = []
        # blocks of at most _BLOCK (point, neighbour) entries: memory stays bounded however
        # many points need a large k (issue 14)
        step = max(1, _BLOCK // kk)
        for s0 in range(0, pending.size, step):
            rows = pending[s0:s0 + step]
            d, j = tree.query(P[rows], k=kk, distance_upper_bound=radius, workers=workers)
            if kk == 1:
                d, j = d[:, None], j[:, None]
            found = j < q
            jc = np.where(found, j, 0)
            dots = np.einsum("ikc,ic->ik", NQ[jc], NP[rows])
            ok = found & ((dots > cos_min) | zq[jc] | zp[rows][:, None])
            has = ok.any(axis=1)
            first = ok.argmax(axis=1)
            out[rows[has]] = jc[has, first[has]]
            more.append(rows[(~has) & found[:, -1]])  # all k within the radius, none compatible
            del d, j, found, jc, dots, ok
        if kk >= q:
            break
        pending = np.concatenate(more)
        kk = min(q, kk * 4)
    return out


def pair_triangles(Vs, Fs, Vt, Ft, threshold=0.05, max_normal_angle_deg=90.0,
                   relative=True, source_mask=None, target_mask=None):
    """Pair source and target triangles of two meshes placed in a common frame.

    Vs: (ns, 3), Fs: (ms, 3); Vt: (nt, 3), Ft: (mt, 3). threshold: largest centroid
    distance, as a fraction of the source bounding-box diagonal when ``relative`` (else
    in the meshes' units; the box is that of the vertices of Fs, loose vertices left out). source_mask (ms,) / target_mask (mt,): triangles allowed to
    pair (default all). Returns (K, 2) int64 unique rows (source_tri, target_tri), sorted.
    """
    Vs, Fs = as_mesh(Vs, Fs, "source")
    Vt, Ft = as_mesh(Vt, Ft, "target")
    threshold = float(threshold)
    if not np.isfinite(threshold) or threshold < 0:
        raise CorrespondenceError(f"pair threshold must be a finite number >= 0, got {threshold}")
    radius = threshold * bounding_box_diagonal(Vs[np.unique(Fs)]) if relative else threshold
    cos_min = float(np.cos(np.radians(max_normal_angle_deg)))
    if max_normal_angle_deg == 90.0:
        cos_min = 0.0
    sid = np.arange(Fs.shape[0]) if source_mask is None else np.flatnonzero(source_mask)
    tid = np.arange(Ft.shape[0]) if target_mask is None else np.flatnonzero(target_mask)
    if sid.size == 0 or tid.size == 0 or not radius > 0:
        return np.zeros((0, 2), dtype=np.int64)
    cs = Vs[Fs[sid]].mean(axis=1)
    ct = Vt[Ft[tid]].mean(axis=1)
    ns = triangle_normals(Vs, Fs[sid])
    nt = triangle_normals(Vt, Ft[tid])
    return pair_centroids(cs, ns, sid, ct, nt, tid, radius, cos_min, Ft.shape[0])


def pair_centroids(cs, ns, sid, ct, nt, tid, radius, cos_min, n_target, tree_s=None,
                   tree_t=None, workers=1):
    """The pairing of :func:`pair_triangles` from prepared triangle data (issue 14: a caller that
    already has the centroids, normals or trees of a dense mesh passes them in).

    cs (a, 3), ns (a, 3) unit normals (zero rows: no normal test), sid (a,) triangle ids of the
    source triangles allowed to pair; ct, nt, tid the same for the target (b,); radius in the
    meshes' units; cos_min the cosine of the largest normal angle; n_target the target's
    triangle count. tree_s / tree_t: optional cKDTrees of cs / ct; workers: query threads.
    Returns (K, 2) int64 unique rows (source_tri, target_tri), sorted.
    """
    if sid.size == 0 or tid.size == 0 or not radius > 0:
        return np.zeros((0, 2), dtype=np.int64)
    tree_s = cKDTree(cs) if tree_s is None else tree_s
    tree_t = cKDTree(ct) if tree_t is None else tree_t
    # each target triangle -> nearest compatible source triangle
    j = nearest_compatible(ct, nt, cs, ns, radius, cos_min, tree=tree_s, workers=workers)
    a = np.stack([sid[j[j >= 0]], tid[j >= 0]], axis=1)
    # each source triangle -> nearest compatible target triangle
    i = nearest_compatible(cs, ns, ct, nt, radius, cos_min, tree=tree_t, workers=workers)
    b = np.stack([sid[i >= 0], tid[i[i >= 0]]], axis=1)
    pairs = np.concatenate([a, b]).astype(np.int64)
    if pairs.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    mt = np.int64(n_target)
    key = sorted_unique(pairs[:, 0] * mt + pairs[:, 1])   # sorted by (source, target)
    return np.stack([key // mt, key % mt], axis=1)
