"""Issue 3 must-hold: a walk transferred through a fitted correspondence (different
resolution, triangulation, scale and placement) lands within 1% of the diagonal (RMS) of
the same walk skinned directly on the target (the source's walk resampled on the target and
placed like it: a 2.5x larger target strides 2.5x as far)."""
import numpy as np
import pytest

from deformation_transfer.correspondence import FitSettings, fit_correspondence
from deformation_transfer.tooling.procedural import make_creature, marker_pairs
from deformation_transfer.tooling.procedural.animation import skin, walk_cycle
from deformation_transfer.solver import TransferSolver


@pytest.mark.parametrize("fitted", ["source", "target"])
def test_walk_transfers_within_one_percent(fitted):
    a = make_creature("horse", target_triangles=1800, seed=1)
    # rotation_z stays 0: the method transfers the motion unrotated
    b = make_creature("horse", target_triangles=4200, seed=5, triangulation="random",
                      scale=2.5, location=(3.0, -2.0, 1.0))
    c = fit_correspondence(a.vertices, a.triangles, b.vertices, b.triangles, marker_pairs(a, b),
                           FitSettings(fitted=fitted))
    assert abs(c.motion_scale - 2.5) < 1e-9
    src = skin(a, walk_cycle(a, n_frames=6))
    # ground truth: the same walk resampled on the target, placed like it (walk_cycle of a
    # placed creature is the placed walk, see test_procedural_animation)
    truth = skin(b, walk_cycle(b, n_frames=6))
    solver = TransferSolver(b.vertices, b.triangles, c.pairs,
                            source_vertices=a.vertices, source_triangles=a.triangles,
                            motion_scale=c.motion_scale)
    out = solver.transfer(src)
    diag = b.diagonal
    rms = np.sqrt(((out - truth) ** 2).sum(-1).mean()) / diag
    motion = np.sqrt(((truth - b.vertices) ** 2).sum(-1).mean()) / diag
    assert motion > 0.05                                 # the animation really moves
    assert rms < 0.01
    # the walk's travel scales with the target: its centroid moves 2.5x the source's
    travel_s = src[-1].mean(0) - src[0].mean(0)
    travel_o = out[-1].mean(0) - out[0].mean(0)
    assert np.linalg.norm(travel_o - 2.5 * travel_s) < 0.05 * np.linalg.norm(2.5 * travel_s)
