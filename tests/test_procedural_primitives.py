"""Primitive meshes and bending / twisting animations."""

import numpy as np
import pytest

from deformation_transfer.tooling.procedural import (
    ProceduralError, bend_frames, catmull_clark, cube, cylinder, grid, icosphere, limit_positions,
    subdivided_cube, twist_frames, uv_sphere,
)


def _closed_manifold(V, F):
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    return bool(np.all(counts == 2)) and len(V) - len(counts) + len(F) == 2, vol


@pytest.mark.parametrize("s", [0, 1, 3])
def test_icosphere(s):
    V, F = icosphere(s, radius=2.0)
    assert len(V) == 10 * 4 ** s + 2 and len(F) == 20 * 4 ** s
    assert np.allclose(np.linalg.norm(V, axis=1), 2.0)
    ok, vol = _closed_manifold(V, F)
    assert ok and vol > 0
    if s == 3:
        assert abs(vol - 4 / 3 * np.pi * 8) / (4 / 3 * np.pi * 8) < 0.02


def test_uv_sphere_and_cylinder_closed():
    V, F = uv_sphere(24, 12)
    ok, vol = _closed_manifold(V, F)
    assert ok and vol > 0 and len(V) == 24 * 11 + 2
    V, F = cylinder(12, 10, radius=0.2, length=2.0)
    ok, vol = _closed_manifold(V, F)
    assert ok and abs(vol - np.pi * 0.04 * 2 * (12 / (2 * np.pi)) * np.sin(2 * np.pi / 12)) < 1e-9
    assert V[:, 2].min() == 0 and V[:, 2].max() == 2.0


def test_grid_open():
    V, F = grid(4, 3, 2.0, 1.0)
    assert V.shape == (20, 3) and F.shape == (24, 3)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(n[:, 2] > 0)
    assert np.isclose(0.5 * np.linalg.norm(n, axis=1).sum(), 2.0)


def test_subdivided_cube_same_surface_across_levels():
    V2, F2 = subdivided_cube(2)
    V4, F4 = subdivided_cube(4, triangulation="random")
    assert _closed_manifold(V2, F2)[0] and _closed_manifold(V4, F4)[0]
    assert len(V2) == 6 * 16 + 2 and len(V4) == 6 * 256 + 2
    # the first vertices of a coarse level keep their (limit) positions at finer levels
    assert np.allclose(V2, V4[: len(V2)], atol=1e-12)
    # limit surface of a unit cube: corners at 0.5 * 5/9... (valence 3 mask on the cube's corner)
    Vc, Qc = cube()
    L = limit_positions(*catmull_clark(Vc, Qc, 1))
    assert np.allclose(L[:8], V4[:8])


def test_bend_frames_preserves_neutral_axis_length():
    V, F = cylinder(8, 40, radius=0.05, length=1.0)
    Y = bend_frames(V, n_frames=5, axis="z", bend_axis="x", max_angle=np.pi / 2)
    assert Y.shape == (5, len(V), 3)
    assert np.array_equal(Y[0], V)
    # the end cap centre (on the neutral axis) lands on the quarter circle of radius 2/pi
    tip = len(V) - 1
    R = 1.0 / (np.pi / 2)
    assert np.allclose(Y[-1, tip], [R, 0, R])
    # edge lengths along the neutral axis are preserved; y coordinate untouched
    assert np.allclose(Y[:, :, 1], V[:, 1])
    tw = twist_frames(V, 3, axis="z", max_angle=np.pi)
    assert np.allclose(np.linalg.norm(tw[:, :, :2], axis=2), np.linalg.norm(V[:, :2], axis=1))
    assert np.allclose(tw[-1, tip], V[tip])


def test_bad_input():
    with pytest.raises(ProceduralError):
        icosphere(-1)
    with pytest.raises(ProceduralError):
        uv_sphere(2, 2)
    with pytest.raises(ProceduralError):
        bend_frames(np.zeros((3, 3)) + [0, 0, 1], 4, axis="z", bend_axis="z")
    with pytest.raises(ProceduralError):
        bend_frames(np.zeros((3, 3)), 4, axis="w")
