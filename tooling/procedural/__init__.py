"""Procedural test / benchmark / demo data (no bpy): quadruped creatures with skeleton, skin
weights, landmarks and a walk cycle; primitives; bending animations. See docs/ARCHITECTURE.md,
section "procedural/ API"."""

from .errors import ProceduralError
from .subdivision import catmull_clark, limit_positions, chord_refine, triangulate_quads
from .creature import KINDS, BONES, Creature, make_creature, marker_pairs, vertex_normals, bump, place
from .rig import (
    quat_to_matrix, matrix_to_quat, quat_multiply, axis_angle_to_quat, bone_rest_matrices,
    object_to_local_rotation, local_to_object_rotation, forward_kinematics, deform_matrices,
    linear_blend_skin,
)
from .animation import Animation, GAITS, walk_cycle, rest_animation, skin
from .primitives import (
    icosphere, uv_sphere, grid, cylinder, cube, subdivided_cube, remesh_sphere, bend_frames, twist_frames,
)
