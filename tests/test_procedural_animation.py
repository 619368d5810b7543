"""Walk cycles, forward kinematics conventions and linear blend skinning of procedural creatures."""

import numpy as np
import pytest

from deformation_transfer.tooling.procedural import (
    ProceduralError, axis_angle_to_quat, bone_rest_matrices, forward_kinematics, local_to_object_rotation,
    make_creature, matrix_to_quat, object_to_local_rotation, quat_multiply, quat_to_matrix, rest_animation,
    skin, walk_cycle,
)


@pytest.fixture(scope="module")
def horse():
    return make_creature("horse", 3000)


def test_skin_at_rest_is_rest(horse):
    anim = rest_animation(horse, 3)
    Y = skin(horse, anim)
    assert Y.shape == (3, len(horse.vertices), 3)
    assert np.abs(Y - horse.vertices).max() < 1e-12
    assert np.allclose(anim.pose_matrices, horse.bone_rest[None])


def test_walk_shapes_and_motion(horse):
    anim = walk_cycle(horse, n_frames=48)
    b = len(horse.bones)
    assert anim.rotations.shape == (48, b, 4) and anim.locations.shape == (48, b, 3)
    assert anim.pose_matrices.shape == (48, b, 4, 4) and anim.root_translation.shape == (48, 3)
    assert np.allclose(np.linalg.norm(anim.rotations, axis=-1), 1.0)
    Y = skin(horse, anim)
    assert np.all(np.isfinite(Y))
    # it walks forward (+X), the feet move relative to the body, and the body stays rigid-ish
    assert anim.root_translation[-1, 0] > anim.root_translation[0, 0] + 0.1
    assert np.allclose(anim.root_translation[:, 1], 0)
    lm = horse.landmarks
    rel = Y[:, lm["hoof.FL"]] - Y[:, lm["back"]]
    assert np.ptp(rel[:, 0]) > 0.2  # the front hoof swings by > 20 cm relative to the back
    # frames differ from each other, and the mesh keeps its size (no explosion)
    assert np.abs(Y[10] - Y[0]).max() > 0.05
    ext = np.ptp(Y, axis=1)
    assert np.all(ext < 1.5 * np.ptp(horse.vertices, axis=0) + 1e-9)
    # feet stay near the ground: the lowest point is within 15 % of leg length of z=0
    assert np.all(np.abs(Y[:, :, 2].min(axis=1)) < 0.15 * horse.params["leg_length"])


@pytest.mark.parametrize("gait", ["walk", "trot", "gallop"])
def test_gaits_loop(horse, gait):
    n = 24
    anim = walk_cycle(horse, n_frames=n + 1, cycles=(n + 1) / n, gait=gait)
    # frame n is one full cycle after frame 0: same local rotations, root moved by one stride
    assert np.allclose(anim.rotations[n], anim.rotations[0], atol=1e-9)
    Y = skin(horse, anim)
    d = Y[n] - Y[0]
    assert np.allclose(d, d.mean(axis=0), atol=1e-9)


def test_fk_matches_object_space_rotation_about_heads(horse):
    """A single bone rotated in object axes turns its children rigidly about its head."""
    b = len(horse.bones)
    i = horse.bones.index("thigh_front.L")
    q_obj = np.zeros((1, b, 4))
    q_obj[..., 0] = 1
    ang = 0.4
    q_obj[0, i] = axis_angle_to_quat([0, 1.0, 0], ang)
    q_loc = object_to_local_rotation(horse.bone_rest, q_obj)
    assert np.allclose(local_to_object_rotation(horse.bone_rest, q_loc), q_obj)
    P = forward_kinematics(horse.bone_rest, horse.bone_parents, q_loc)
    R = quat_to_matrix(q_obj[0, i])
    h = horse.bone_heads[i]
    for child in ("thigh_front.L", "shin_front.L", "foot_front.L"):
        j = horse.bones.index(child)
        # new head = h + R (old head - h); new axes = R @ old axes
        assert np.allclose(P[0, j, :3, 3], h + R @ (horse.bone_heads[j] - h))
        assert np.allclose(P[0, j, :3, :3], R @ horse.bone_rest[j, :3, :3])
    k = horse.bones.index("thigh_front.R")
    assert np.allclose(P[0, k], horse.bone_rest[k])


def test_quaternion_helpers():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    R = quat_to_matrix(q)
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(matrix_to_quat(R), q)
    q2 = rng.normal(size=(50, 4))
    assert np.allclose(quat_to_matrix(quat_multiply(q, q2)), R @ quat_to_matrix(q2))
    # rotation by 90 degrees about z takes x to y
    assert np.allclose(quat_to_matrix(axis_angle_to_quat([0, 0, 1.0], np.pi / 2)) @ [1, 0, 0], [0, 1, 0])


def test_bone_rest_roll_zero_convention():
    """Blender's vec_roll_to_mat3 with roll 0: known axes for a few directions."""
    heads = np.zeros((4, 3))
    tails = np.array([[0, 1.0, 0], [0, 0, -1.0], [1.0, 0, 0], [0, -1.0, 0]])
    M = bone_rest_matrices(heads, tails)
    assert np.allclose(M[0, :3, :3], np.eye(3))
    # pointing down: X stays X, Z becomes +Y
    assert np.allclose(M[1, :3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    # pointing +X: X axis becomes -Y
    assert np.allclose(M[2, :3, 0], [0, -1, 0]) and np.allclose(M[2, :3, 2], [0, 0, 1])
    # pointing -Y: Blender's special case (X and Y flipped)
    assert np.allclose(M[3, :3, :3], np.diag([-1.0, -1.0, 1.0]))
    with pytest.raises(ProceduralError):
        bone_rest_matrices(np.zeros((1, 3)), np.zeros((1, 3)))


def test_placed_creature_walks_along_its_forward_axis():
    c = make_creature("cat", 2000, rotation_z=90.0, scale=3.0)
    anim = walk_cycle(c, 12)
    t = anim.root_translation[-1] - anim.root_translation[0]
    assert abs(t[0]) < 1e-9 and t[1] > 0
    Y = skin(c, anim)
    assert np.all(np.isfinite(Y))


def test_bad_input(horse):
    with pytest.raises(ProceduralError):
        walk_cycle(horse, 0)
    with pytest.raises(ProceduralError):
        walk_cycle(horse, 10, gait="canter")
    with pytest.raises(ProceduralError):
        skin(horse, None)


def test_walk_of_remeshed_placed_copy_is_the_placed_walk():
    """Ground truth for transfer tests: the same kind at another resolution / triangulation /
    placement walks exactly like the placed source at the shared (level-1) vertices."""
    from deformation_transfer.tooling.procedural import place
    src = make_creature("horse", 4000)
    tgt = make_creature("horse", 9000, seed=2, triangulation="random", scale=1.7, rotation_z=40.0,
                        location=(0.5, -1.0, 0.2))
    Ys = skin(src, walk_cycle(src, 12))
    Yt = skin(tgt, walk_cycle(tgt, 12))
    n1 = src.n_level1
    expected = place(Ys[:, :n1], 1.7, 40.0, (0.5, -1.0, 0.2))
    assert np.abs(Yt[:, :n1] - expected).max() < 1e-9 * tgt.diagonal
