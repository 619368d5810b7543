"""Procedural creatures: closed manifold meshes of the requested size, deterministic, stable
landmarks, smooth skin weights, same surface at different resolutions."""

import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from deformation_transfer.tooling.procedural import (
    KINDS, ProceduralError, bump, make_creature, marker_pairs, vertex_normals,
)


def _edge_counts(F):
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return e, counts


def _components(n, F):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return connected_components(g, directed=False)[0]


def _signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0


def _point_triangle_distance(P, A, B, C):
    """Exact distance from points P (N,3) to triangles (A,B,C) (N,3) each (Ericson's regions)."""
    ab, ac, ap = B - A, C - A, P - A
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = P - B
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = P - C
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) < 1e-300, 1e-300, denom)
    v, w = vb / denom, vc / denom
    Q = A + ab * v[:, None] + ac * w[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        cases = [
            ((d1 <= 0) & (d2 <= 0), A),
            ((d3 >= 0) & (d4 <= d3), B),
            ((d6 >= 0) & (d5 <= d6), C),
            ((va <= 0) & (d1 >= 0) & (d3 <= 0), A + ab * np.nan_to_num(d1 / (d1 - d3))[:, None]),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), A + ac * np.nan_to_num(d2 / (d2 - d6))[:, None]),
            ((vc <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0),
             B + (C - B) * np.nan_to_num((d4 - d3) / ((d4 - d3) + (d5 - d6)))[:, None]),
        ]
    done = np.zeros(len(P), dtype=bool)
    out = Q.copy()
    for m, X in cases:
        m = m & ~done
        out[m] = X[m]
        done |= m
    return np.linalg.norm(P - out, axis=1)


def _surface_distance(P, V, F, k=12):
    """Distance from points P to the triangle surface (V, F), candidates = k nearest centroids."""
    cen = V[F].mean(axis=1)
    _, cand = cKDTree(cen).query(P, k=k)
    best = np.full(len(P), np.inf)
    for j in range(k):
        t = F[cand[:, j]]
        best = np.minimum(best, _point_triangle_distance(P, V[t[:, 0]], V[t[:, 1]], V[t[:, 2]]))
    return best


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_closed_manifold_genus0_single_component(kind):
    c = make_creature(kind, 3000, seed=1)
    V, F = c.vertices, c.triangles
    assert V.dtype == np.float64 and F.dtype == np.int64 and F.shape[1] == 3
    assert np.all(np.isfinite(V))
    e, counts = _edge_counts(F)
    assert np.all(counts == 2)
    n_edges = len(counts)
    assert len(V) - n_edges + len(F) == 2  # Euler characteristic of a sphere
    assert _components(len(V), F) == 1
    assert _signed_volume(V, F) > 0  # outward orientation
    # consistent orientation: every directed edge appears exactly once
    d = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    assert len(np.unique(d, axis=0)) == len(d)
    # no degenerate triangles
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert area.min() > 1e-8 * c.diagonal ** 2
    # quads and triangles agree
    assert len(F) == 2 * len(c.quads)
    assert np.all(np.sort(F[0::2].ravel()) >= 0)
    assert set(np.unique(c.quads[c.tri_to_quad[0]])) >= set(F[0])


@pytest.mark.parametrize("target", [5000, 10000, 14400, 16800, 44000])
def test_triangle_count_hits_target(target):
    c = make_creature("horse", target)
    assert abs(len(c.triangles) - target) <= 0.05 * target
    assert len(c.vertices) == len(c.triangles) // 2 + 2


def test_84k_triangles_fast():
    t = time.perf_counter()
    c = make_creature("elephant", 84000)
    dt = time.perf_counter() - t
    print(f"make_creature elephant 84k: {len(c.vertices)} V / {len(c.triangles)} T in {dt:.3f} s")
    assert abs(len(c.triangles) - 84000) <= 0.02 * 84000
    assert dt < 2.0


def test_deterministic_and_seed_changes_triangulation():
    a = make_creature("camel", 6000, seed=3, triangulation="random")
    b = make_creature("camel", 6000, seed=3, triangulation="random")
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    assert np.array_equal(a.weights, b.weights)
    c = make_creature("camel", 6000, seed=4, triangulation="random")
    assert not np.array_equal(a.triangles, c.triangles)


def test_landmarks_identical_across_kinds_and_resolutions():
    horse_lo = make_creature("horse", 2000)
    horse_hi = make_creature("horse", 20000, triangulation="random", seed=7)
    camel = make_creature("camel", 9000)
    assert horse_lo.landmarks == horse_hi.landmarks == camel.landmarks
    assert len(horse_lo.landmarks) >= 50
    n1 = horse_lo.n_level1
    # the first n_level1 vertices are limit-surface points: identical at every resolution
    assert np.allclose(horse_lo.vertices[:n1], horse_hi.vertices[:n1], atol=1e-12)
    # but the camel's differ (other shape)
    assert not np.allclose(horse_lo.vertices[:n1], camel.vertices[:n1])
    # semantic sanity: hooves at the bottom, ears above the nose's back, left is +Y, front is +X
    V, lm = horse_hi.vertices, horse_hi.landmarks
    assert all(V[lm[f"hoof.{leg}"], 2] < 0.1 for leg in ("FL", "FR", "HL", "HR"))
    assert V[lm["hoof.FL"], 1] > 0 > V[lm["hoof.FR"], 1]
    assert V[lm["hoof.FL"], 0] > V[lm["hoof.HL"], 0]
    assert V[lm["nose"], 0] > V[lm["withers"], 0] > V[lm["back"], 0] > V[lm["croup"], 0] > V[lm["tail_tip"], 0]
    assert V[lm["ear.L"], 1] > V[lm["ear.R"], 1]
    assert V[lm["back"], 2] > V[lm["belly.0"], 2]


def test_back_normal_points_up():
    c = make_creature("horse", 8000)
    n = c.landmark_normal("back")
    assert abs(np.linalg.norm(n) - 1) < 1e-12
    assert n[2] > 0.95
    nl = c.landmark_normal("flank.L")
    assert nl[1] > 0.9


def test_same_surface_at_two_resolutions():
    a = make_creature("horse", 16800)
    b = make_creature("horse", 44000, triangulation="random", seed=5)
    diag = a.diagonal
    d_ab = _surface_distance(a.vertices, b.vertices, b.triangles) / diag
    d_ba = _surface_distance(b.vertices, a.vertices, a.triangles) / diag
    print(f"horse 16.8k vs 44k: mean {d_ab.mean():.2e}/{d_ba.mean():.2e}, max {d_ab.max():.2e}/{d_ba.max():.2e} of diagonal")
    assert max(d_ab.mean(), d_ba.mean()) < 5e-4
    assert max(d_ab.max(), d_ba.max()) < 1e-2
    # and a coarse one (level 1) is still within 0.5 % on average
    c = make_creature("horse", 2000)
    d_ca = _surface_distance(c.vertices, b.vertices, b.triangles) / diag
    print(f"horse 2k vs 44k: mean {d_ca.mean():.2e} max {d_ca.max():.2e}")
    assert d_ca.mean() < 5e-3


def test_weights_rows_sum_to_one_and_are_smooth():
    c = make_creature("lion", 8000)
    W = c.weights
    assert W.shape == (len(c.vertices), len(c.bones))
    assert np.all(W >= 0)
    assert np.allclose(W.sum(1), 1.0, atol=1e-12)
    assert np.all((W > 0).sum(1) <= 4)
    # neighbouring vertices have similar weights (smoothness): max jump across an edge is small
    F = c.triangles
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    jump = np.abs(W[e[:, 0]] - W[e[:, 1]]).max()
    assert jump < 0.35
    # hooves belong to their foot bones
    for leg, bone in (("FL", "foot_front.L"), ("HR", "foot_hind.R")):
        assert W[c.landmarks[f"hoof.{leg}"], c.bones.index(bone)] > 0.9
    assert W[c.landmarks["nose"], c.bones.index("head")] > 0.99


def test_skeleton_arrays():
    c = make_creature("dog", 3000, scale=2.0, rotation_z=30.0, location=(1, 2, 3))
    b = len(c.bones)
    assert c.bone_heads.shape == c.bone_tails.shape == (b, 3)
    assert c.bone_parents.shape == (b,) and c.bone_parents[0] == -1
    assert np.all(c.bone_parents[1:] < np.arange(1, b)) and np.all(c.bone_parents[1:] >= 0)
    R = c.bone_rest
    assert np.allclose(R[:, :3, 3], c.bone_heads)
    y = (c.bone_tails - c.bone_heads) / np.linalg.norm(c.bone_tails - c.bone_heads, axis=1, keepdims=True)
    assert np.allclose(R[:, :3, 1], y)
    assert np.allclose(np.swapaxes(R[:, :3, :3], 1, 2) @ R[:, :3, :3], np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R[:, :3, :3]), 1.0)
    # placement: the forward axis is rotated by 30 degrees
    assert np.allclose(c.forward, [np.cos(np.pi / 6), np.sin(np.pi / 6), 0])
    ref = make_creature("dog", 3000)
    assert np.allclose(c.vertices, np.array([1, 2, 3]) + 2.0 * ref.vertices @ np.array(
        [[np.cos(np.pi / 6), -np.sin(np.pi / 6), 0], [np.sin(np.pi / 6), np.cos(np.pi / 6), 0], [0, 0, 1]]).T)


def test_marker_pairs():
    a = make_creature("cat", 7200)
    b = make_creature("lion", 5000, triangulation="random")
    m = marker_pairs(a, b)
    assert m.dtype == np.int64 and m.shape[1] == 2 and len(m) == len(a.landmarks)
    assert np.array_equal(m[:, 0], m[:, 1])
    m80 = marker_pairs(a, b, count=80)
    assert m80.shape == (80, 2) and len(np.unique(m80[:, 0])) == 80
    assert m80.max() < min(len(a.vertices), len(b.vertices))
    m10 = marker_pairs(a, b, count=10)
    assert len(np.unique(m10[:, 0])) == 10 and set(m10[:, 0]) <= set(a.landmarks.values())
    with pytest.raises(ProceduralError):
        marker_pairs(a, b, count=0)


def test_bump_apex_moves_along_normal():
    c = make_creature("horse", 4000)
    i = c.landmarks["back"]
    h = 0.05
    V2 = bump(c.vertices, c.triangles, i, height=h, radius=0.2)
    n = c.landmark_normal("back")
    assert np.allclose(V2[i] - c.vertices[i], h * n)
    far = np.linalg.norm(c.vertices - c.vertices[i], axis=1) > 0.2
    assert np.array_equal(V2[far], c.vertices[far])
    assert np.allclose(vertex_normals(c.vertices, c.triangles)[i], n, atol=1e-12)


def test_bad_input():
    with pytest.raises(ProceduralError):
        make_creature("unicorn")
    with pytest.raises(ProceduralError):
        make_creature("horse", neck_lenght=1.0)
    with pytest.raises(ProceduralError):
        make_creature("horse", leg_length=-1.0)
    with pytest.raises(ProceduralError):
        make_creature("horse", 5000, triangulation="zigzag")
    with pytest.raises(ProceduralError):
        make_creature("horse", 0)
    with pytest.raises(ValueError):
        make_creature("horse", body_length=float("nan"))
