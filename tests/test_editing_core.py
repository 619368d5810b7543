"""Animation editing core (editing/, thesis ch. 4): identity edits, posed vs reference mode, a local
bump on a walking creature, several keyframed edits, blending algebra, the folded right-hand side."""
import numpy as np
import pytest

from deformation_transfer.editing import (EditError, EditPropagator, PolarPair, keyframe_weights, polar,
                                          regularised_inverse)
from deformation_transfer.tooling.procedural import bump, make_creature, vertex_normals
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
from deformation_transfer.solver import TransferSolver, deformation_gradients
from deformation_transfer.solver.framed import FramedTransferSolver
from deformation_transfer.solver.mesh import bounding_box_diagonal


@pytest.fixture(scope="module")
def walker():
    c = make_creature("horse", 3000)
    X = skin(c, walk_cycle(c, 12))
    return c, X


def tube(nx=40, ns=12, length=4.0, radius=0.3):
    """Open tube along +x: V (nx*ns, 3), F (2*(nx-1)*ns, 3), outward-facing."""
    x = np.linspace(0.0, length, nx)
    a = 2 * np.pi * np.arange(ns) / ns
    V = np.stack([np.repeat(x, ns), np.tile(radius * np.cos(a), nx), np.tile(radius * np.sin(a), nx)], axis=1)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ns), indexing="ij")
    i, j = i.ravel(), j.ravel()
    v00, v01 = i * ns + j, i * ns + (j + 1) % ns
    v10, v11 = v00 + ns, v01 + ns
    F = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return V, F


def bend(V, angles, center=2.0, width=1.0):
    """Linear-blend-skinned bend of a tube about +z at x=center: frames (k, n, 3)."""
    w = np.clip((V[:, 0] - (center - width / 2)) / width, 0, 1)
    w = w * w * (3 - 2 * w)
    c = np.array([center, 0.0, 0.0])
    out = []
    for th in angles:
        R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
        out.append((1 - w)[:, None] * V + w[:, None] * ((V - c) @ R.T + c))
    return np.array(out)


@pytest.mark.parametrize("mode", ["posed", "reference"])
@pytest.mark.parametrize("formulation", ["frames", "folded"])
def test_identity_edit_reproduces_every_frame(walker, mode, formulation):
    c, X = walker
    d = c.diagonal
    ep = EditPropagator(c.vertices, c.triangles, X, {5: X[5].copy()}, mode=mode, formulation=formulation)
    Y = ep.propagate()
    err = np.abs(Y - X).max() / d
    print(f"identity edit ({mode}, {formulation}): max error {err:.2e} of the diagonal")
    assert len(ep.subset) == 0
    assert err < 1e-8


def test_posed_mode_reproduces_a_strongly_rotated_edited_frame():
    V, F = tube()
    X = bend(V, np.radians([0, 20, 45, 70, 90, 90]))
    x = 4  # the tip is rotated by 90 degrees
    d = bounding_box_diagonal(V)
    f = np.clip((V[:, 0] - 3.0) / 0.5, 0, 1) ** 2
    tip = X[x][V[:, 0] > 3.9].mean(0)
    Xe = X[x] + f[:, None] * (X[x] - tip) * np.array([0.8, 0.0, 0.0])  # widen along world x
    errs = {}
    for mode in ("posed", "reference"):
        Y = EditPropagator(V, F, X, {x: Xe}, mode=mode).propagate()
        errs[mode] = np.abs(Y[x] - Xe).max() / d
        assert np.isfinite(Y).all()
    print(f"edited frame error: posed {errs['posed']:.2e}, reference {errs['reference']:.2e} of the diagonal")
    assert errs["posed"] < 1e-6
    assert errs["reference"] > 1e-2


def test_local_bump_on_walking_creature_stays_in_place(walker):
    c, X = walker
    P, F, d = c.vertices, c.triangles, c.diagonal
    apex = c.landmarks["back"]
    h, r, x = 0.03 * d, 0.08 * d, 4
    Xe = bump(X[x], F, apex, h, r)
    Y = EditPropagator(P, F, X, {x: Xe}).propagate()
    far = np.linalg.norm(P - P[apex], axis=1) > d / 5
    heights, far_err = [], []
    for y in range(len(X)):
        n = vertex_normals(X[y], F)[apex]
        heights.append(float((Y[y, apex] - X[y, apex]) @ n))
        far_err.append(np.linalg.norm(Y[y, far] - X[y, far], axis=1).max() / d)
    print("apex height / bump height per frame:", np.round(np.array(heights) / h, 4))
    print(f"largest far-vertex motion: {max(far_err):.2e} of the diagonal")
    assert np.all(np.abs(np.array(heights) - h) <= 0.1 * h)
    assert max(far_err) <= 0.005


def test_frames_and_folded_formulations(walker):
    c, X = walker
    P, F, d = c.vertices, c.triangles, c.diagonal
    # Consistent case: a rigidly moving mesh (every edited gradient field is a mesh's).
    ang = np.radians([0, 30, 60, 90])
    Xr = np.array([P @ np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]).T
                   + [a, 0.1, 0] for a in ang])
    Xe = bump(Xr[2], F, c.landmarks["knee.FL"], 0.03 * d, 0.1 * d)
    Ya = EditPropagator(P, F, Xr, {2: Xe}, formulation="frames").propagate()
    Yb = EditPropagator(P, F, Xr, {2: Xe}, formulation="folded").propagate()
    consistent = np.abs(Ya - Yb).max() / d
    # Inconsistent case: a local edit across the blended skin weights of a knee during a walk.
    Xe = bump(X[4], F, c.landmarks["knee.FL"], 0.03 * d, 0.1 * d)
    Ya = EditPropagator(P, F, X, {4: Xe}, formulation="frames").propagate()
    Yb = EditPropagator(P, F, X, {4: Xe}, formulation="folded").propagate()
    local = np.abs(Ya - Yb).max() / d
    edit = np.abs(Xe - X[4]).max() / d
    print(f"frames vs folded: consistent {consistent:.2e}, local knee edit on a walk {local:.2e} "
          f"of the diagonal (edit size {edit:.2e})")
    assert consistent < 1e-8  # rounding level (the inconsistent local edit below: ~1e-4)
    assert local < 0.05 * edit
    assert np.abs(Ya[4] - Xe).max() / d < 1e-6 and np.abs(Yb[4] - Xe).max() / d < 1e-6


def test_two_keyframed_edits(walker):
    c, X = walker
    P, F, d = c.vertices, c.triangles, c.diagonal
    apex = c.landmarks["back"]
    a, b, ha, hb, r = 3, 9, 0.02 * d, 0.05 * d, 0.08 * d
    Xa, Xb = bump(X[a], F, apex, ha, r), bump(X[b], F, apex, hb, r)
    ep = EditPropagator(P, F, X, {b: Xb, a: Xa})
    assert ep.formulation == "folded" and ep.keys == [a, b]
    Y = ep.propagate()
    assert np.abs(Y[a] - Xa).max() / d < 1e-6
    assert np.abs(Y[b] - Xb).max() / d < 1e-6

    def height(y):
        return float((Y[y, apex] - X[y, apex]) @ vertex_normals(X[y], F)[apex])
    mid = (a + b) // 2
    print(f"apex height midway: {height(mid) / d:.4f} (expected {(ha + hb) / 2 / d:.4f}) of the diagonal")
    assert abs(height(mid) - (ha + hb) / 2) < 0.1 * (ha + hb) / 2
    # Outside [a, b] the nearest edit is held: equal to propagating that edit alone (same formulation).
    Ya = EditPropagator(P, F, X, {a: Xa}, formulation="folded").propagate()
    Yb = EditPropagator(P, F, X, {b: Xb}, formulation="folded").propagate()
    assert np.abs(Y[:a] - Ya[:a]).max() / d < 1e-9
    assert np.abs(Y[b + 1:] - Yb[b + 1:]).max() / d < 1e-9
    for y in list(range(a)) + list(range(b + 1, len(X))):
        want = ha if y < a else hb
        assert abs(height(y) - want) < 0.1 * want


def test_folded_rhs_matches_public_solve(walker):
    c, X = walker
    P, F = c.vertices, c.triangles
    rng = np.random.default_rng(1)
    sub = np.sort(rng.choice(len(F), 300, replace=False))
    E = np.eye(3) + 0.2 * rng.standard_normal((3, len(sub), 3, 3))
    from deformation_transfer.solver import invert_frames, triangle_frames
    Vinv, _ = invert_frames(triangle_frames(P, F)[sub])
    fs = FramedTransferSolver(P, F, subset=sub)
    Y = fs.solve_framed(X[:3], lambda s, e: Vinv[None] @ E[s:e])
    S = deformation_gradients(P, F, X[:3])
    S[:, sub] = S[:, sub] @ E
    ref = TransferSolver(P, F, None).solve(S)
    d = c.diagonal
    D = Y - ref  # solve_framed leaves the placement to its caller: equal up to a translation
    assert np.abs(D - D.mean(axis=1, keepdims=True)).max() / d < 1e-9


def test_framed_solver_with_tilted_frames_matches_transfer(walker):
    """solve_framed keeps only the normal columns it needs: equal to transfer() up to translation."""
    c, X = walker
    P, F = c.vertices, c.triangles
    from deformation_transfer.solver import triangle_frames
    R = triangle_frames(P, F)
    E = np.array([[1, 0, 0.3], [0, 1, 0], [0.2, 0, 1.0]])
    R[:50] = E @ R[:50]
    fs = FramedTransferSolver(P, F, target_frames=R)
    assert len(fs._normal_tris) == 50
    ref = TransferSolver(P, F, None, source_vertices=P, source_triangles=F, target_frames=R).transfer(X)
    D = fs.solve_framed(X) - ref
    assert np.abs(D - D.mean(axis=1, keepdims=True)).max() / c.diagonal < 1e-9


def test_polar_blend_keeps_rotations_rigid():
    th = np.radians(90)
    Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    Ea = np.diag([1.0, 1.0, 1.0])[None]
    Eb = (Rz @ np.diag([2.0, 1.0, 1.0]))[None]
    pair = PolarPair(Ea, Eb)
    M = pair.blend(0.5)[0]
    Q, H = polar(M[None])
    half = np.radians(45)
    R45 = np.array([[np.cos(half), -np.sin(half), 0], [np.sin(half), np.cos(half), 0], [0, 0, 1]])
    assert np.allclose(Q[0], R45, atol=1e-12)
    assert np.allclose(H[0], np.diag([1.5, 1.0, 1.0]), atol=1e-12)
    assert np.array_equal(pair.blend(0.0), Ea) and np.array_equal(pair.blend(1.0), Eb)
    # A plain linear blend would shrink: det((I + Rz)/2) = 0.5 for the rotation part.
    assert abs(np.linalg.det(Q[0]) - 1) < 1e-12
    assert keyframe_weights([2, 6], 0) == (0, 0, 0.0) and keyframe_weights([2, 6], 9) == (1, 1, 0.0)
    assert keyframe_weights([2, 6], 3) == (0, 1, 0.25)


def test_regularised_inverse_never_nan():
    rng = np.random.default_rng(0)
    S = rng.standard_normal((5, 3, 3))
    S[1] = 0.0
    S[2, :, 2] = 0.0  # singular
    S[3] = np.diag([1.0, 1.0, 1e-14])
    inv = regularised_inverse(S)
    assert np.isfinite(inv).all()
    assert np.allclose(inv[0] @ S[0], np.eye(3), atol=1e-12)
    assert np.allclose(inv[4] @ S[4], np.eye(3), atol=1e-12)
    assert np.array_equal(inv[1], np.zeros((3, 3)))
    # Posed mode with a collapsed triangle in the edited frame still gives finite output.
    V, F = tube(10, 6)
    X = bend(V, np.radians([0, 45]))
    X[1, F[0, 1]] = X[1, F[0, 0]]
    X[1, F[0, 2]] = X[1, F[0, 0]]
    Xe = X[1] + 0.01
    Xe[:10] += 0.05
    Y = EditPropagator(V, F, X, {1: Xe}).propagate()
    assert np.isfinite(Y).all()


def test_bad_input_raises_one_line_errors(walker):
    c, X = walker
    P, F = c.vertices, c.triangles
    with pytest.raises(EditError, match="vertices but the reference"):
        EditPropagator(P, F, X, {2: X[2][:-1]})
    with pytest.raises(EditError, match="outside the animation"):
        EditPropagator(P, F, X, {12: X[2]})
    with pytest.raises(EditError, match="unknown edit mode"):
        EditPropagator(P, F, X, {2: X[2]}, mode="sideways")
    with pytest.raises(EditError, match="no edited frame"):
        EditPropagator(P, F, X, {})
    with pytest.raises(EditError, match="exactly one edit"):
        EditPropagator(P, F, X, {1: X[1], 2: X[2]}, formulation="frames")
    bad = X[2].copy()
    bad[0, 0] = np.nan
    with pytest.raises(EditError, match="non-finite"):
        EditPropagator(P, F, X, {2: bad})
    for e in (EditError("x"),):
        assert isinstance(e, ValueError)


@pytest.mark.parametrize("keys", [(3,), (3, 15)])
def test_propagating_in_batches_equals_the_whole_animation(keys):
    """propagate(batch, offset=b) over consecutive batches gives the whole-animation result
    (issue 10: the Blender job streams long shots), one edit or several (blended), loose vertices
    included; the edits are given as (original, edited) pairs, no frames held."""
    from deformation_transfer.tooling.procedural.primitives import bend_frames, icosphere
    V, F = icosphere(2, 1.0)
    V = np.vstack([V, [[3.0, 0.0, 0.0]]])  # a loose vertex
    X = bend_frames(V, 20, axis=2, bend_axis=0, max_angle=1.0)
    edits = {k: X[k] + (0.05 * (k + 1)) * (X[k][:, 2:3] > 0.5) for k in keys}
    full = EditPropagator(V, F, X, edits).propagate()
    ep = EditPropagator(V, F, None, {k: (X[k], e) for k, e in edits.items()})
    parts = np.concatenate([ep.propagate(X[b:b + 6], offset=b) for b in range(0, 20, 6)])
    assert np.abs(parts - full).max() <= 1e-9
    assert np.abs(full - X).max() > 0.01  # the edit did something
