"""Scan-like (irregular, noisy) triangulations of a procedural surface, for benchmarks; no bpy.

Procedural creatures are evenly triangulated, which hides the cost of closest-point queries on
real meshes (scans, decimated or hand-made models): there, sliver triangles sit next to large
ones, density varies from region to region, a few faces are duplicated and thin parts bring
the two sides of the surface close together. ``scanlike`` re-triangulates a mesh that way while
keeping its first ``n_keep`` vertices (the creature's landmark / level-1 ids, so marker pairs
still name the same surface points) exactly where they are:

1. tangential jitter of the other vertices (by up to ``jitter`` times their mean edge length)
   and normal noise (``noise`` times the bounding-box diagonal): irregular triangle shapes;
2. two rounds of 1 -> 3 splits of the triangles in random patches, each new vertex close to one
   edge (barycentric weight ``U(0.005, 0.06)`` on the opposite corner): slivers next to the
   large unsplit triangles, and a density that varies by up to ~9x;
3. ``duplicates`` of the triangles appended again (exact duplicate faces).

    scanlike(V, F, n_keep=0, seed=0, split_fraction=0.45, jitter=0.35, noise=1e-4,
             duplicates=0.002) -> (V2 (n2, 3), F2 (m2, 3))
    scanlike_creature(kind, n_vertices, seed=0, thin=True, **placement) -> (creature, V2, F2)
"""

import numpy as np

from .errors import ProceduralError

__all__ = ["scanlike", "scanlike_creature"]

# scanlike_creature(thin=True): tail thickness factor (legs 0.8x). With the defaults below the
# closest-point queries onto these meshes cost about 2-2.5x those onto the even procedural
# triangulation (measured on the 2-core machine), like the real meshes of issue 12.
THIN = 0.7
LEGS = 1.0


def _vertex_normals(V, F):
    c = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for i in range(3):
        np.add.at(N, F[:, i], c)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)


def _mean_edge(V, F):
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    L = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    s = np.bincount(e.ravel(), weights=np.repeat(L, 2), minlength=len(V))
    c = np.bincount(e.ravel(), minlength=len(V))
    return s / np.maximum(c, 1)


def _patches(V, F, fraction, rng):
    """Boolean mask of about ``fraction`` of the triangles, in round random patches."""
    C = V[F].mean(axis=1)
    m = len(F)
    want = int(round(fraction * m))
    chosen = np.zeros(m, dtype=bool)
    if want <= 0:
        return chosen
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    from scipy.spatial import cKDTree
    tree = cKDTree(C)
    while chosen.sum() < want:
        centre = C[rng.integers(m)]
        r = diag * rng.uniform(0.02, 0.08)
        chosen[tree.query_ball_point(centre, r)] = True
    return chosen


def _split(V, F, mask, rng, sliver):
    """1 -> 3 split of the triangles in ``mask`` at a point close to one of their edges."""
    idx = np.flatnonzero(mask)
    k = len(idx)
    if k == 0:
        return V, F
    T = F[idx]
    eps = rng.uniform(sliver[0], sliver[1], size=k)   # weight of the corner opposite the edge
    w = np.empty((k, 3))
    w[:, 2] = eps
    t = rng.uniform(0.3, 0.7, size=k)
    w[:, 0] = (1 - eps) * t
    w[:, 1] = (1 - eps) * (1 - t)
    roll = rng.integers(0, 3, size=k)                 # which corner is the far one
    rows = np.arange(k)[:, None]
    order = (np.arange(3)[None, :] + roll[:, None]) % 3
    T = T[rows, order]                                # rotate the corners (orientation kept)
    P = np.einsum("kj,kjc->kc", w, V[T])
    new = len(V) + np.arange(k)
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    F2 = F.copy()
    F2[idx] = np.stack([a, b, new], axis=1)           # the sliver along edge a-b
    extra = np.concatenate([np.stack([b, c, new], 1), np.stack([c, a, new], 1)])
    return np.vstack([V, P]), np.vstack([F2, extra])


def scanlike(V, F, n_keep=0, seed=0, split_fraction=0.45, jitter=0.35, noise=1e-4,
             duplicates=0.002, sliver=(0.005, 0.06)):
    """Irregular, noisy re-triangulation of the closed or open triangle mesh (V (n, 3), F (m, 3)).

    n_keep: vertices ``0..n_keep-1`` keep their positions and indices (landmarks); every
    original vertex keeps its index, new ones are appended. seed: all randomness. split_fraction:
    share of the triangles split in the first round (half of it again in the second).
    jitter: tangential displacement, fraction of each vertex's mean edge length. noise: normal
    displacement, fraction of the bounding-box diagonal. duplicates: share of the triangles
    appended a second time. sliver: range of the new vertex's weight on the corner opposite the
    edge it is put close to (small: thin slivers). Returns (V2 (n + s, 3) float64, F2 (m + 2 s + d, 3) int64).
    Deterministic given all arguments.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    for name, val, hi in (("split_fraction", split_fraction, 1.0), ("jitter", jitter, 0.49),
                          ("noise", noise, 0.05), ("duplicates", duplicates, 0.5)):
        if not (np.isfinite(val) and 0 <= val <= hi):
            raise ProceduralError(f"{name} must be between 0 and {hi}, got {val!r}")
    if not 0 <= int(n_keep) <= len(V):
        raise ProceduralError("n_keep must be between 0 and the vertex count")
    rng = np.random.default_rng(seed)
    free = np.arange(len(V)) >= int(n_keep)
    N = _vertex_normals(V, F)
    d = rng.normal(size=V.shape)
    d -= (d * N).sum(1, keepdims=True) * N            # tangential direction
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    amount = jitter * _mean_edge(V, F) * rng.uniform(0.0, 1.0, size=len(V))
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    X = V + free[:, None] * (amount[:, None] * d + (noise * diag * rng.normal(size=len(V)))[:, None] * N)
    if not (len(sliver) == 2 and 0 < sliver[0] <= sliver[1] < 1):
        raise ProceduralError(f"sliver must be a range (lo, hi) in (0, 1), got {sliver!r}")
    X, F2 = _split(X, F, _patches(X, F, split_fraction, rng), rng, sliver)
    X, F2 = _split(X, F2, _patches(X, F2, 0.5 * split_fraction, rng), rng, sliver)
    nd = int(round(duplicates * len(F2)))
    if nd:
        F2 = np.vstack([F2, F2[rng.choice(len(F2), size=nd, replace=False)]])
    return np.ascontiguousarray(X), np.ascontiguousarray(F2)


def scanlike_creature(kind, n_vertices, seed=0, thin=True, split_fraction=0.3, scan=None,
                      **placement):
    """A procedural creature re-triangulated by ``scanlike`` to about ``n_vertices`` vertices.

    The creature is built with fewer vertices so that the splits bring it to the size; its
    landmark / level-1 vertices (``creature.n_level1``) keep their ids and positions, so
    ``marker_pairs`` of two such creatures still pair the same surface points. thin: the tail
    made thin (0.3x) and the legs slimmer (0.8x): parts whose two sides are close.
    scan: optional dict of further ``scanlike`` arguments (jitter, noise, duplicates, sliver).
    ``**placement``: scale, rotation_z, location for ``make_creature``.
    Returns (creature (the base mesh: its vertices are the first of V2), V2, F2).
    """
    from .creature import KINDS, _DEFAULTS, make_creature
    if kind not in KINDS:
        raise ProceduralError(f"unknown creature kind {kind!r}")
    shape = {}
    if thin:
        p = dict(_DEFAULTS)
        p.update(KINDS[kind])
        shape = {"tail_thickness": THIN * p["tail_thickness"],
                 "leg_thickness": LEGS * p["leg_thickness"]}
    # splits add s1 = f m0 and s2 = (f / 2)(m0 + 2 s1) vertices to a base of n0 = m0 / 2 + 2
    f = split_fraction
    grow = 1.0 + 2.0 * f + f * (1.0 + 2.0 * f)
    scan = dict({"jitter": 0.25, "sliver": (0.02, 0.1)}, **(scan or {}))
    m0 = max(1400, int(round(2.0 * n_vertices / grow)))
    best = None
    for _ in range(4):  # the patches overshoot or undershoot: correct the base size, keep the best
        c = make_creature(kind, target_triangles=m0, seed=seed, **placement, **shape)
        V2, F2 = scanlike(c.vertices, c.triangles, n_keep=c.n_level1, seed=seed + 1000,
                          split_fraction=split_fraction, **scan)
        if best is None or abs(len(V2) - n_vertices) < abs(len(best[1]) - n_vertices):
            best = (c, V2, F2)
        if abs(len(V2) - n_vertices) <= 0.02 * n_vertices:
            break
        m0 = max(1400, int(round(m0 * (n_vertices / len(V2)) ** 0.7)))
    return best
