"""Mesh primitives (their one home): validation, triangulation, areas, quality, the degenerate-triangle
rule, normals, bounding-box diagonal, connected components, and the sorted unique keys that pair and
index lists are deduplicated by.

All functions are vectorised over triangles. ``V`` is ``(n, 3)`` float64, ``F`` is ``(m, 3)`` int64.
"""
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .errors import MeshError


def as_vertices(V, name="mesh"):
    """Return ``V`` as a C-contiguous ``(n, 3)`` float64 array, or raise MeshError."""
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (n, 3), got {V.shape}")
    if len(V) == 0:
        raise MeshError(f"{name}: the mesh has no vertices")
    if not np.isfinite(V).all():
        raise MeshError(f"{name}: {int((~np.isfinite(V)).any(axis=1).sum())} vertices have non-finite coordinates")
    return np.ascontiguousarray(V)


def as_triangles(F, n_vertices, name="mesh"):
    """Return ``F`` as a ``(m, 3)`` int64 array with indices in ``[0, n_vertices)``, or raise MeshError."""
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"{name}: triangles must have shape (m, 3), got {F.shape}")
    if len(F) == 0:
        raise MeshError(f"{name}: the mesh has no faces")
    if not np.issubdtype(F.dtype, np.integer):
        if not np.all(np.equal(np.mod(F, 1), 0)):
            raise MeshError(f"{name}: triangle indices must be integers")
    F = np.ascontiguousarray(F, dtype=np.int64)
    if F.min() < 0 or F.max() >= n_vertices:
        raise MeshError(f"{name}: a face refers to vertex {int(F.max() if F.max() >= n_vertices else F.min())}, "
                        f"but the mesh has {n_vertices} vertices")
    return F


def triangulate_polygons(polygons):
    """Fan-triangulate polygons.

    ``polygons`` is either a list of vertex-index sequences, or a tuple
    ``(loop_start (p,), loop_total (p,), corner_verts (l,))`` as in Blender meshes.
    Returns ``(F (m, 3) int64, tri_to_poly (m,) int64)``.
    """
    if isinstance(polygons, tuple) and len(polygons) == 3:
        loop_start, loop_total, corner_verts = (np.asarray(a, dtype=np.int64) for a in polygons)
    else:
        polygons = [list(p) for p in polygons]
        loop_total = np.array([len(p) for p in polygons], dtype=np.int64)
        loop_start = np.concatenate([[0], np.cumsum(loop_total)[:-1]]).astype(np.int64)
        corner_verts = np.array([i for p in polygons for i in p], dtype=np.int64)
    if np.any(loop_total < 3):
        raise MeshError("a face has fewer than three corners")
    n_tris = loop_total - 2
    tri_to_poly = np.repeat(np.arange(len(loop_total), dtype=np.int64), n_tris)
    # k-th triangle of a polygon is (c0, c_{k+1}, c_{k+2})
    first = np.repeat(loop_start, n_tris)
    k = np.arange(len(tri_to_poly), dtype=np.int64) - np.repeat(np.cumsum(n_tris) - n_tris, n_tris)
    F = np.stack([corner_verts[first], corner_verts[first + k + 1], corner_verts[first + k + 2]], axis=1)
    return F, tri_to_poly


def triangle_normals_raw(V, F):
    """Unnormalised normals ``(v2-v1) x (v3-v1)``; works on ``(..., n, 3)`` vertex batches."""
    V = np.asarray(V)
    v1 = V[..., F[:, 0], :]
    return np.cross(V[..., F[:, 1], :] - v1, V[..., F[:, 2], :] - v1)


def triangle_areas(V, F):
    """Triangle areas ``(m,)`` (same units as ``V`` squared)."""
    return 0.5 * np.linalg.norm(triangle_normals_raw(V, F), axis=-1)


def edge_quality(e1, e2):
    """Shape quality ``(m,)`` in ``[0, 1]`` of the triangles with edge vectors ``e1 = v2 - v1`` and
    ``e2 = v3 - v1`` (each ``(m, 3)``): ``q = 4 sqrt(3) area / (|e1|^2 + |e2|^2 + |e2 - e1|^2)``,
    1 for equilateral, 0 for zero-area or sliver triangles (and for non-finite input)."""
    s = (e1 ** 2).sum(1) + (e2 ** 2).sum(1) + ((e2 - e1) ** 2).sum(1)
    area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.where(s > 0, 4.0 * np.sqrt(3.0) * area / np.where(s > 0, s, 1.0), 0.0)
    return np.where(np.isfinite(q), q, 0.0)


def triangle_quality(V, F):
    """Shape quality in ``[0, 1]`` per triangle ``(m,)`` (see :func:`edge_quality`)."""
    V = np.asarray(V)
    a = V[F[:, 0]]
    return edge_quality(V[F[:, 1]] - a, V[F[:, 2]] - a)


# The one rule for "degenerate triangle", shared by the fitting (excluded from its energies, never
# paired) and the transfer (zero weight): shape quality at most DEGENERATE_QUALITY (slivers and
# zero-area triangles), or doubled area at most DEGENERATE_SIZE times the squared bounding-box
# diagonal of the mesh (specks far below the mesh's scale, whose gradients are ill-conditioned).
DEGENERATE_QUALITY = 1e-8
DEGENERATE_SIZE = 1e-18


def degenerate_edges(e1, e2, scale):
    """(m,) bool: the triangles with edge vectors e1, e2 ``(m, 3)`` are degenerate (see
    DEGENERATE_QUALITY) in a mesh whose bounding-box diagonal is ``scale``."""
    doubled_area = np.linalg.norm(np.cross(e1, e2), axis=1)
    return (edge_quality(e1, e2) <= DEGENERATE_QUALITY) | ~(doubled_area > DEGENERATE_SIZE * scale * scale)


def degenerate_triangles(V, F, scale=None):
    """(m,) bool mask of the degenerate triangles of the mesh V (n, 3), F (m, 3) (the shared rule,
    see DEGENERATE_QUALITY); scale: the reference length, default the bounding-box diagonal of V."""
    V = np.asarray(V, dtype=np.float64)
    a = V[F[:, 0]]
    return degenerate_edges(V[F[:, 1]] - a, V[F[:, 2]] - a,
                            bounding_box_diagonal(V) if scale is None else scale)


def triangle_normals(V, F):
    """Unit triangle normals (m, 3); zero rows for zero-area triangles."""
    c = triangle_normals_raw(V, F)
    n = np.linalg.norm(c, axis=1, keepdims=True)
    out = np.zeros_like(c)
    ok = n[:, 0] > 0
    out[ok] = c[ok] / n[ok]
    return out


def vertex_normals(V, F):
    """Area-weighted unit vertex normals (n, 3) of V (n, 3), F (m, 3); zero rows for vertices with
    no area around them (in no triangle, or only in zero-area ones)."""
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    c = triangle_normals_raw(V, F)
    n = V.shape[0]
    acc = np.zeros((n, 3))
    idx = F.ravel()
    for d in range(3):
        acc[:, d] = np.bincount(idx, weights=np.repeat(c[:, d], 3), minlength=n)
    ln = np.linalg.norm(acc, axis=1, keepdims=True)
    ok = ln[:, 0] > 0
    acc[ok] /= ln[ok]
    acc[~ok] = 0.0
    return acc


def triangle_centroids(V, F):
    """Centroids ``(..., m, 3)``; works on vertex batches ``(..., n, 3)``."""
    V = np.asarray(V)
    return (V[..., F[:, 0], :] + V[..., F[:, 1], :] + V[..., F[:, 2], :]) / 3.0


def bounding_box_diagonal(V):
    """Length of the axis-aligned bounding box diagonal of ``V`` (n, 3); 0 for one point."""
    V = np.asarray(V, dtype=np.float64)
    return float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))


def vertex_triangle_incidence(F, n_vertices, mask=None):
    """Sparse ``(n, m)`` 0/1 matrix: vertex i is a corner of triangle t (only triangles in ``mask``)."""
    m = len(F)
    cols = np.repeat(np.arange(m), 3)
    rows = F.reshape(-1)
    data = np.ones(3 * m)
    if mask is not None:
        data = data * np.repeat(np.asarray(mask, dtype=np.float64), 3)
    M = sp.csr_matrix((data, (rows, cols)), shape=(n_vertices, m))
    M.eliminate_zeros()
    return M


def vertex_components(F, n_vertices, mask=None):
    """Connected components of vertices linked by the triangles in ``mask``.

    Returns ``(n_components, labels (n,))``; a vertex touching no masked triangle is its own component.
    """
    if mask is not None:
        F = F[np.asarray(mask, dtype=bool)]
    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    G = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    return connected_components(G, directed=False)


def sorted_unique(keys):
    """``np.unique`` of a 1-D integer array ``keys`` (sorted ascending), by a sort and a mask:
    numpy 2's hash-based unique is ~50x slower on millions of int64 keys (3.0 s against 0.05 s for
    1.4M pairs)."""
    a = np.sort(keys)
    return a[np.r_[True, a[1:] != a[:-1]]] if len(a) else a
