"""Walk / trot / gallop cycles for procedural creatures, and linear blend skinning of them.

Rotation frames (so that a Blender armature reproduces the poses exactly):

* ``Animation.rotations`` ``(k,b,4)`` wxyz = Blender ``PoseBone.rotation_quaternion`` (mode
  'QUATERNION'): the rotation about the bone's head, expressed in the bone's own rest frame
  (``Creature.bone_rest``, roll 0), relative to the parent's pose;
* ``Animation.locations`` ``(k,b,3)`` = Blender ``PoseBone.location`` (also in the bone's rest
  frame); only the root ("hips") moves: ``locations[:, 0] = B_root^T root_translation``;
* ``Animation.rotations_object`` ``(k,b,4)``: the same rotations with their axes in object
  (armature) rest space, ``R_object = B R_local B^T``;
* ``Animation.pose_matrices`` ``(k,b,4,4)`` = Blender ``PoseBone.matrix`` (object space);
* ``Animation.deform_matrices`` = ``pose_matrices @ inv(bone_rest)``; the posed mesh is
  ``sum_b w_b * deform_b @ v`` (:func:`skin`), which is what the Armature modifier computes
  with vertex groups (no envelopes, no preserve volume).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .creature import Creature
from .errors import ProceduralError
from .rig import (
    axis_angle_to_quat,
    deform_matrices,
    forward_kinematics,
    linear_blend_skin,
    object_to_local_rotation,
)

__all__ = ["Animation", "walk_cycle", "rest_animation", "skin", "GAITS"]

# phase offset of each leg (FL, FR, HL, HR) within the cycle
GAITS = {
    "walk": {"HL": 0.0, "FL": 0.25, "HR": 0.5, "FR": 0.75},
    "trot": {"HL": 0.0, "FR": 0.0, "HR": 0.5, "FL": 0.5},
    "gallop": {"HL": 0.0, "HR": 0.1, "FL": 0.45, "FR": 0.55},
}


@dataclasses.dataclass
class Animation:
    """Per-frame skeleton pose of a creature (see module docstring for the frames).

    rotations (k,b,4) wxyz; locations (k,b,3); rotations_object (k,b,4); root_translation
    (k,3) object space; pose_matrices (k,b,4,4); deform_matrices (k,b,4,4); fps (frames per
    second, for keyframing at Blender frames ``frame_start + i``).
    """

    rotations: np.ndarray
    locations: np.ndarray
    rotations_object: np.ndarray
    root_translation: np.ndarray
    pose_matrices: np.ndarray
    deform_matrices: np.ndarray
    fps: float = 24.0

    @property
    def n_frames(self) -> int:
        return len(self.rotations)


def _animation_from_object(creature: Creature, q_obj: np.ndarray, root_t: np.ndarray, fps: float) -> Animation:
    rest = creature.bone_rest
    q_loc = object_to_local_rotation(rest, q_obj)
    loc = np.zeros(q_obj.shape[:2] + (3,))
    loc[:, 0] = root_t @ rest[0, :3, :3]  # B^T t for each frame
    pose = forward_kinematics(rest, creature.bone_parents, q_loc, loc)
    return Animation(
        rotations=q_loc, locations=loc, rotations_object=np.asarray(q_obj, dtype=np.float64),
        root_translation=np.asarray(root_t, dtype=np.float64), pose_matrices=pose,
        deform_matrices=deform_matrices(rest, pose), fps=float(fps),
    )


def rest_animation(creature: Creature, n_frames: int = 1) -> Animation:
    """Every bone at rest for ``n_frames`` frames (identity rotations, zero translation)."""
    q = np.zeros((int(n_frames), len(creature.bones), 4))
    q[..., 0] = 1.0
    return _animation_from_object(creature, q, np.zeros((int(n_frames), 3)), 24.0)


def walk_cycle(creature: Creature, n_frames: int = 48, cycles: float = 1.0, gait: str = "walk",
               stride: float | None = None, swing: float = 25.0, knee: float = 40.0,
               bob: float | None = None, neck: float = 6.0, tail: float = 12.0,
               fps: float = 24.0) -> Animation:
    """A procedural gait of ``n_frames`` frames covering ``cycles`` gait cycles.

    gait: "walk" | "trot" | "gallop". stride: distance travelled forward per cycle (default
    1.6 x leg length x sin(swing)); swing: thigh swing amplitude (degrees); knee: knee / hock
    flexion during the swing phase (degrees); bob: vertical body bob amplitude (default 2 %
    of leg length); neck / tail: nod and sway amplitudes (degrees). Frame ``i`` is at phase
    ``cycles * i / n_frames``, so with an integer ``cycles`` the animation loops (frame
    ``n_frames`` would equal frame 0 up to the forward travel). The root moves along
    ``creature.forward``.
    """
    if not isinstance(creature, Creature):
        raise ProceduralError("walk_cycle needs a Creature")
    if int(n_frames) < 1:
        raise ProceduralError("n_frames must be >= 1")
    if gait not in GAITS:
        raise ProceduralError(f"unknown gait {gait!r} (choose from {', '.join(GAITS)})")
    k = int(n_frames)
    nb = len(creature.bones)
    idx = {n: i for i, n in enumerate(creature.bones)}
    # leg length in object units (after placement scale)
    Lg = float(np.linalg.norm(creature.bone_heads[idx["thigh_front.L"]] - creature.bone_tails[idx["foot_front.L"]]))
    sw = np.radians(swing)
    if stride is None:
        stride = 1.6 * Lg * np.sin(sw)
    if bob is None:
        bob = 0.02 * Lg
    phase = cycles * np.arange(k) / k  # (k,)
    lateral = creature.left
    vertical = creature.up
    q = np.zeros((k, nb, 4))
    q[..., 0] = 1.0

    def rot(axis, ang):
        return axis_angle_to_quat(np.broadcast_to(axis, (len(ang), 3)), ang)

    names = {"FL": ("front", "L"), "FR": ("front", "R"), "HL": ("hind", "L"), "HR": ("hind", "R")}
    two_pi = 2 * np.pi
    for leg, off in GAITS[gait].items():
        fh, lr = names[leg]
        ph = (phase + off) % 1.0
        # thigh: forward (foot toward +forward) at ph=0, back at 0.5; rotation about +left
        # by a negative angle moves a downward bone forward
        th = sw * np.cos(two_pi * ph)
        flex = np.radians(knee) * np.clip(np.sin(two_pi * (ph - 0.5)), 0.0, None) ** 1.5
        sign = 1.0 if fh == "front" else -1.0  # front knee folds back, hind hock forward
        q[:, idx[f"thigh_{fh}.{lr}"]] = rot(lateral, -th)
        q[:, idx[f"shin_{fh}.{lr}"]] = rot(lateral, sign * flex)
        q[:, idx[f"foot_{fh}.{lr}"]] = rot(lateral, -sign * 0.6 * flex)
    nod = np.radians(neck) * np.sin(2 * two_pi * phase)
    q[:, idx["neck.1"]] = rot(lateral, nod)
    q[:, idx["head"]] = rot(lateral, -0.7 * nod)
    for n, name in enumerate(("tail.1", "tail.2", "tail.3")):
        q[:, idx[name]] = rot(vertical, np.radians(tail) * (0.5 + 0.5 * n) * np.sin(two_pi * phase - 0.6 * n))
    q[:, idx["hips"]] = rot(creature.forward, np.radians(2.0) * np.sin(two_pi * phase))
    root_t = (stride * phase)[:, None] * creature.forward + (bob * np.cos(2 * two_pi * phase))[:, None] * vertical
    return _animation_from_object(creature, q, root_t, fps)


def skin(creature: Creature, animation: Animation) -> np.ndarray:
    """Posed vertices ``(k, n, 3)`` by linear blend skinning of the creature's rest vertices."""
    if not isinstance(creature, Creature) or not isinstance(animation, Animation):
        raise ProceduralError("skin needs a Creature and an Animation")
    return linear_blend_skin(creature.vertices, creature.weights, animation.deform_matrices)
