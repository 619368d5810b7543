"""Solver correctness against independent truths (issue 2 'Must hold')."""
import numpy as np
import pytest

from deformation_transfer.solver import (FullTransferSolver, MeshError, TransferSolver, bounding_box_diagonal,
                                         cholespy_available, deformation_gradients, fourth_vertex,
                                         triangle_areas, triangle_centroids, triangle_frames)
from solver_meshes import icosphere, midpoint_subdivide, rotation, wobble

needs_cholespy = pytest.mark.skipif(not cholespy_available(), reason="cholespy not installed")


def test_fourth_vertex_and_gradients_match_definition():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(3, 3))
    F = np.array([[0, 1, 2]])
    c = np.cross(V[1] - V[0], V[2] - V[0])
    assert np.allclose(fourth_vertex(V, F)[0], V[0] + c / np.sqrt(np.linalg.norm(c)), rtol=0, atol=1e-15)
    A = rng.normal(size=(3, 3))
    T = deformation_gradients(V, F, V @ A.T)[0]
    # T maps the reference edges onto the posed edges exactly.
    E_ref = triangle_frames(V, F)[0][:, :2]
    E_pos = triangle_frames(V @ A.T, F)[0][:, :2]
    assert np.allclose(T @ E_ref, E_pos, atol=1e-12)
    # Batched frames give the same answer frame by frame.
    Vb = np.stack([V, V @ A.T, 2 * V])
    Tb = deformation_gradients(V, F, Vb)
    assert Tb.shape == (3, 1, 3, 3)
    assert np.allclose(Tb[1], T, atol=1e-12) and np.allclose(Tb[0], np.eye(3), atol=1e-12)


def test_self_transfer_reproduces_every_frame_including_global_motion():
    V, F = icosphere(3)
    frames = wobble(V, 6)
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F)
    X = solver.transfer(frames)
    diag = bounding_box_diagonal(V)
    assert np.abs(X - frames).max() < 1e-8 * diag
    # The gradient-level entry point with the source's displacements agrees.
    X2 = solver.solve(deformation_gradients(V, F, frames), displacements=solver.source_displacements(frames))
    assert np.abs(X2 - frames).max() < 1e-8 * diag


def _random_problem(seed=0, subdivisions=2):
    rng = np.random.default_rng(seed)
    V, F = icosphere(subdivisions)
    V = V * [1.0, 0.7, 1.3] + rng.normal(scale=0.02, size=V.shape)
    m = len(F)
    ms = 150
    pairs = np.stack([rng.integers(0, ms, 2 * m), rng.integers(0, m, 2 * m)], axis=1)
    pairs = np.concatenate([pairs, pairs[:40]])  # repeated rows, unsorted
    S = rng.normal(size=(4, ms, 3, 3))  # inconsistent: no mesh has these gradients
    return V, F, pairs, S


def test_reduced_system_equals_full_sumner_system():
    V, F, pairs, S = _random_problem()
    reduced = TransferSolver(V, F, pairs)
    full = FullTransferSolver(V, F, pairs)
    assert reduced.unpaired.sum() > 10, "the test needs unpaired target triangles"
    assert reduced.system_size * 2 < full.system_size
    Xr, Xf = reduced.solve(S), full.solve(S)
    assert np.abs(Xr - Xf).max() < 1e-9 * bounding_box_diagonal(V)
    # Not trivially equal: the result is far from the reference.
    assert np.abs(Xr - V).max() > 0.1
    # The factored blocks hold no stored zeros (the full system's element matrices have exact
    # zeros; kept, they made SuperLU's ordering fill ~10x more), and equal the whole normal
    # matrix's blocks.
    for s in (reduced, full):
        K = s._split.K_ff
        assert K.nnz and np.all(K.data != 0)
        L = s.normal_matrix.tocsr()[s._free][:, s._free]
        assert abs(K - L).max() <= 1e-12 * abs(L).max()


def test_reduced_equals_full_with_per_triangle_frames():
    V, F, pairs, S = _random_problem(seed=3)
    rng = np.random.default_rng(4)
    E = np.eye(3) + 0.3 * rng.normal(size=(len(F), 3, 3))
    frames = np.einsum("mij,mjk->mik", E, triangle_frames(V, F))  # not a connected mesh
    Xr = TransferSolver(V, F, pairs, target_frames=frames).solve(S)
    Xf = FullTransferSolver(V, F, pairs, target_frames=frames).solve(S)
    assert np.abs(Xr - Xf).max() < 1e-9 * bounding_box_diagonal(V)
    # The mesh's own frames give the same system as no frames at all.
    X0 = TransferSolver(V, F, pairs).solve(S)
    X1 = TransferSolver(V, F, pairs, target_frames=triangle_frames(V, F)).solve(S)
    assert np.abs(X0 - X1).max() < 1e-12


@needs_cholespy
def test_superlu_equals_cholespy():
    V, F, pairs, S = _random_problem(seed=5, subdivisions=3)
    a = TransferSolver(V, F, pairs, backend="superlu")
    b = TransferSolver(V, F, pairs, backend="cholespy")
    assert (a.backend, b.backend) == ("superlu", "cholespy")
    assert np.abs(a.solve(S) - b.solve(S)).max() < 1e-9 * bounding_box_diagonal(V)


def test_unknown_backend_is_a_clear_error():
    V, F = icosphere(1)
    with pytest.raises(ValueError, match="unknown solver backend"):
        TransferSolver(V, F, None, backend="magic")


def _two_spheres(subdivisions, offset=3.0):
    V1, F1 = icosphere(subdivisions)
    V2, F2 = icosphere(subdivisions, radius=0.5, center=(offset, 0, 0))
    return np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)]), len(V1), len(F1)


def test_disconnected_target_parts_follow_their_paired_source_regions():
    Vs, Fs, ns, ms = _two_spheres(2)
    # Target: the same two spheres, finer (midpoint subdivided: same surface, same centroids).
    Vt, Ft = midpoint_subdivide(Vs, Fs)
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    k = 4
    frames = np.repeat(Vs[None], k, axis=0).copy()
    for f in range(k):
        frames[f, :ns] = Vs[:ns] @ rotation([0, 0, 1], 0.3 * f).T + [0.5 * f, 0, 0]
        frames[f, ns:] = (Vs[ns:] - [3, 0, 0]) * (1 + 0.1 * f) + [3, 0.7 * f, 0]
    solver = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    assert solver.n_components == 2
    X = solver.transfer(frames)
    assert np.isfinite(X).all()
    # Exact answer: the target is the source surface, so the subdivided source frames.
    Xexp = np.array([midpoint_subdivide(fr, Fs)[0] for fr in frames])
    assert np.abs(X - Xexp).max() < 1e-8 * bounding_box_diagonal(Vs)
    # Each part's area-weighted centroid moved like its source part's.
    a = triangle_areas(Vt, Ft)
    big = np.arange(len(Ft)) % m < ms
    c_t = (triangle_centroids(X[-1], Ft)[big] * a[big, None]).sum(0) / a[big].sum()
    assert np.allclose(c_t, [0.5 * (k - 1), 0, 0], atol=1e-9)


def test_rigid_motion_of_the_source_moves_the_target_rigidly():
    Vs, Fs = icosphere(2)
    Vs = Vs * [1.5, 1.0, 0.6]
    Vt, Ft = midpoint_subdivide(Vs, Fs)
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    R = rotation([1, 2, 3], 1.1)
    t = np.array([0.4, -2.0, 5.0])
    solver = TransferSolver(Vt, Ft, pairs, source_vertices=Vs, source_triangles=Fs)
    X = solver.transfer(Vs @ R.T + t)
    assert np.abs(X - (Vt @ R.T + t)).max() < 1e-8 * bounding_box_diagonal(Vt)
    # Identity correspondence too.
    X = TransferSolver(Vs, Fs, None, source_vertices=Vs, source_triangles=Fs).transfer(Vs @ R.T + t)
    assert np.abs(X - (Vs @ R.T + t)).max() < 1e-8 * bounding_box_diagonal(Vs)


def test_degenerate_triangles_give_finite_output_and_a_count():
    V, F = icosphere(2)
    n = len(V)
    extra_v = np.array([[5.0, 0, 0], [6.0, 0, 0], [7.0, 0, 0],   # collinear: zero-area triangle
                        [9.0, 9.0, 9.0],                          # loose vertex
                        V[0]])                                     # duplicate of vertex 0
    V2 = np.vstack([V, extra_v])
    sliver = [0, 1, 1]  # repeated corner: zero area
    F2 = np.vstack([F, [[n, n + 1, n + 2], sliver, [n + 4, F[0, 1], F[0, 2]],  # duplicate vertex, non-manifold edge
                        [F[0, 0], F[0, 1], F[5, 2]]]])
    frames = wobble(V2, 3)
    solver = TransferSolver(V2, F2, None, source_vertices=V2, source_triangles=F2)
    X = solver.transfer(frames)
    assert np.isfinite(X).all()
    assert solver.n_degenerate == 2
    # The good part of the mesh is still reproduced.
    assert np.abs(X[:, :n] - frames[:, :n]).max() < 1e-6
    # A source frame where triangles collapse stays finite too.
    collapsed = frames.copy()
    collapsed[:, F[3]] = collapsed[:, F[3, 0]][:, None]
    assert np.isfinite(solver.transfer(collapsed)).all()


def test_unusable_mesh_is_a_clear_error():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(MeshError, match="zero area"):
        TransferSolver(V, [[0, 1, 2]], None)
    with pytest.raises(MeshError, match="non-finite"):
        TransferSolver(np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]], None)
    with pytest.raises(MeshError, match="refers to vertex 7"):
        TransferSolver(V, [[0, 1, 7]], None)


def test_pinned_vertices_are_held_with_unsorted_repeated_indices():
    V, F = icosphere(2)
    frames = wobble(V, 3)
    pins = np.array([30, 5, 30, 12])
    pos = frames[:, pins] + 0.0
    solver = TransferSolver(V, F, None, source_vertices=V, source_triangles=F, pinned=pins)
    X = solver.transfer(frames, pinned_positions=pos)
    assert np.allclose(X[:, pins], pos, atol=0)
    assert np.abs(X - frames).max() < 1e-8  # consistent pins: still the exact frames
    bad = pos.copy()
    bad[:, 2] += 1.0
    with pytest.raises(MeshError, match="twice"):
        solver.transfer(frames, pinned_positions=bad)
    with pytest.raises(MeshError, match="does not exist"):
        TransferSolver(V, F, None, pinned=[len(V)])


def test_a_few_hundred_thousand_triangles():
    """Production-sized input: a 300k-triangle creature walking, transferred onto itself."""
    from deformation_transfer.tooling.procedural import make_creature, skin, walk_cycle
    c = make_creature("horse", target_triangles=300_000, seed=3)
    assert len(c.triangles) > 280_000
    frames = skin(c, walk_cycle(c, 3))
    solver = TransferSolver(c.vertices, c.triangles, None, source_vertices=c.vertices,
                            source_triangles=c.triangles)
    X = solver.transfer(frames)
    assert np.abs(X - frames).max() < 1e-8 * bounding_box_diagonal(c.vertices)


def test_placement_counts_each_paired_source_triangle_once():
    """Extra pairs on some source triangles must not bias the target's centroid placement."""
    Vs, Fs = icosphere(2)
    Vs = Vs * [2.0, 1.0, 0.7]
    Vt, Ft = midpoint_subdivide(Vs, Fs)
    m = len(Fs)
    pairs = np.stack([np.tile(np.arange(m), 4), np.arange(4 * m)], axis=1)
    tip = np.nonzero(triangle_centroids(Vs, Fs)[:, 0] > 1.5)[0]
    extra = np.stack([np.repeat(tip, 8), np.random.default_rng(0).integers(0, 4 * m, 8 * len(tip))], axis=1)
    R, t = rotation([0, 1, 1], 0.9), np.array([1.0, -3.0, 2.0])
    solver = TransferSolver(Vt, Ft, np.vstack([pairs, extra]), source_vertices=Vs, source_triangles=Fs)
    X = solver.transfer(Vs @ R.T + t)
    a = triangle_areas(Vt, Ft)
    c_ref = (triangle_centroids(Vt, Ft) * a[:, None]).sum(0) / a.sum()
    c_new = (triangle_centroids(X, Ft) * a[:, None]).sum(0) / a.sum()
    c_src = (triangle_centroids(Vs, Fs) * triangle_areas(Vs, Fs)[:, None]).sum(0) / triangle_areas(Vs, Fs).sum()
    # every source triangle is paired, so the target centroid moves like the whole source's
    assert np.allclose(c_new - c_ref, (c_src @ R.T + t) - c_src, atol=1e-9)


def test_motion_scale_scales_the_centroid_motion_only():
    V, F = icosphere(2)
    frames = wobble(V, 3)
    big = 2.5 * V + [4.0, 0, 0]
    plain = TransferSolver(big, F, None, source_vertices=V, source_triangles=F)
    scaled = TransferSolver(big, F, None, source_vertices=V, source_triangles=F, motion_scale=2.5)
    # a target 2.5x the source's size: the exact answer is the source animation scaled and moved
    X = scaled.transfer(frames)
    assert np.abs(X - (2.5 * frames + [4.0, 0, 0])).max() < 1e-8 * bounding_box_diagonal(big)
    # the shape is the same either way; only the translation differs
    Y = plain.transfer(frames)
    D = X - Y
    assert np.abs(D - D.mean(axis=1, keepdims=True)).max() < 1e-9
    with pytest.raises(MeshError, match="motion_scale"):
        TransferSolver(V, F, None, motion_scale=0.0)


def test_pinned_loose_vertex_stays_at_its_pin():
    V, F = icosphere(2)
    V2 = np.vstack([V, [[5.0, 5.0, 5.0]]])  # a loose vertex, pinned
    frames = np.concatenate([wobble(V, 3), np.full((3, 1, 3), 5.0)], axis=1)
    solver = TransferSolver(V2, F, None, source_vertices=V2, source_triangles=F, pinned=[len(V)])
    X = solver.transfer(frames, pinned_positions=[[7.0, 7.0, 7.0]])
    assert np.all(X[:, len(V)] == 7.0)
    assert np.abs(X[:, :len(V)] - frames[:, :len(V)]).max() < 1e-8


def test_editing_frames_are_exact_next_to_a_sliver_triangle():
    """A sliver anywhere in the mesh must not make the framed solver drop the edited triangles'
    out-of-plane columns (it used a mesh-wide magnitude threshold)."""
    from deformation_transfer.editing import EditPropagator
    V, F = icosphere(3)
    n = len(V)
    P = np.vstack([V, [[5.0, 0, 0], [6.0, 0, 0], [5.5, 1e-6, 0]]])
    FF = np.vstack([F, [[n, n + 1, n + 2]]])
    X = np.concatenate([wobble(V, 4), np.repeat(P[None, n:], 4, axis=0)], axis=1)
    Xe = X[2].copy()
    Xe[:n] += np.exp(-((V - V[0]) ** 2).sum(1) / 0.1)[:, None] * 0.2 * V
    for formulation in ("frames", "folded"):
        Y = EditPropagator(P, FF, X, {2: Xe}, formulation=formulation).propagate()
        assert np.abs(Y[2, :n] - Xe[:n]).max() < 1e-8, formulation


def test_fourth_vertex_offsets_in_cache_sized_chunks(monkeypatch):
    """The right-hand side's fourth-vertex offsets, computed in triangle chunks from the stacked
    vertex rows (issue 14), equal c / sqrt(|c|) from np.cross for every frame (independent
    formula), including a zero-area posed triangle (offset 0, never NaN), chunk edges and
    triangles given in any order (rows of the result follow the given triangles)."""
    from deformation_transfer.solver import transfer as tr
    V, F = icosphere(2)
    rng = np.random.default_rng(8)
    X = V[None] + 0.05 * rng.normal(size=(5, len(V), 3))
    X[2, F[7, 1]] = X[2, F[7, 0]]                      # triangle 7 collapses in frame 2
    X[2, F[7, 2]] = X[2, F[7, 0]]
    e1 = X[:, F[:, 1]] - X[:, F[:, 0]]
    e2 = X[:, F[:, 2]] - X[:, F[:, 0]]
    c = np.cross(e1, e2)
    n = np.linalg.norm(c, axis=-1, keepdims=True)
    want = np.where(n > 0, c / np.sqrt(np.where(n > 0, n, 1.0)), 0.0)   # (k, m, 3)
    want = want.transpose(1, 0, 2).reshape(len(F), -1)
    rows = np.ascontiguousarray(X.transpose(1, 0, 2).reshape(len(V), -1))  # (n, 3k) vertex rows
    pick = rng.permutation(len(F))[:200]
    for chunk in (1 << 14, 7 * 5, 1):
        monkeypatch.setattr(tr, "_OFFSET_CHUNK", chunk)
        got = tr._fourth_vertex_offsets_rows(rows, F, np.empty((len(F), rows.shape[1])), tr._Workspace())
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
        assert np.isfinite(got).all()
        sub = tr._fourth_vertex_offsets_rows(rows, F[pick], np.empty((len(pick), rows.shape[1])))
        np.testing.assert_allclose(sub, want[pick], rtol=1e-12, atol=1e-15)


def test_superlu_out_of_memory_is_a_memory_error_not_singular(monkeypatch):
    # SuperLU words a failed allocation as a RuntimeError; the front ends turn MemoryError into
    # their one out-of-memory line, so it must not read as "the system is singular".
    import scipy.sparse as sp
    from deformation_transfer.solver import sparse

    def no_memory(*args, **kwargs):
        raise RuntimeError("SUPERLU_MALLOC fails for buf in intCalloc()")
    monkeypatch.setattr(sparse.spla, "splu", no_memory)
    with pytest.raises(MemoryError, match="could not allocate"):
        sparse.factorize(sp.identity(3, format="csc"), backend="superlu")
