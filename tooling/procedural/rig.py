"""Bone and quaternion maths matching Blender's armature conventions (no bpy).

Conventions (identical to Blender's):

* quaternions are ``(..., 4)`` arrays ``(w, x, y, z)``;
* a bone's rest matrix (Blender ``Bone.matrix_local``) is a ``4x4`` object-space matrix whose
  columns are the bone's X, Y, Z axes and its head; Y points from head to tail. With roll 0
  the axes are those of Blender's ``vec_roll_to_mat3`` (see :func:`bone_rest_matrices`), so an
  armature built with ``edit_bone.head/tail = ...; edit_bone.roll = 0`` has exactly these
  rest matrices;
* a pose bone's ``rotation_quaternion`` ``q`` and ``location`` ``t`` are in the bone's own rest
  frame; its object-space pose matrix (Blender ``PoseBone.matrix``) is
  ``P_i = P_parent @ inv(Rest_parent) @ Rest_i @ T(t) @ R(q)`` (``P_parent = I``, ``Rest_parent = I``
  for a root), and linear blend skinning uses ``P_i @ inv(Rest_i)`` (what Blender's Armature
  modifier does with vertex groups).
"""

from __future__ import annotations

import numpy as np

from .errors import ProceduralError

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "axis_angle_to_quat",
    "bone_rest_matrices",
    "object_to_local_rotation",
    "local_to_object_rotation",
    "forward_kinematics",
    "deform_matrices",
    "linear_blend_skin",
]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` wxyz quaternions (normalised here) -> ``(..., 3, 3)`` rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrices -> ``(..., 4)`` unit wxyz quaternions with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack(
        [
            np.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
            np.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
            np.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1]], -1),
            np.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2]], -1),
        ],
        axis=1,
    )  # (N, 4 candidates, 4)
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    best = np.argmax(diag, axis=1)
    q = cand[np.arange(len(m)), best]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(..., 4)`` wxyz quaternions (rotation b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def axis_angle_to_quat(axis, angle) -> np.ndarray:
    """Axis ``(..., 3)`` (normalised here) and angle ``(...)`` in radians -> ``(..., 4)`` wxyz."""
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    h = 0.5 * angle
    return np.concatenate([np.cos(h)[..., None], np.sin(h)[..., None] * axis], axis=-1)


def bone_rest_matrices(heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Blender rest matrices ``(b, 4, 4)`` of bones with roll 0 (``vec_roll_to_mat3``).

    For the unit direction ``(x, y, z)`` of head -> tail and ``theta = 1 + y`` the axes are
    X = ``(1 - x^2/theta, -x, -x z/theta)``, Y = ``(x, y, z)``, Z = ``(-x z/theta, -z, 1 - z^2/theta)``
    (Blender's special case for bones pointing along -Y is reproduced).
    """
    heads = np.asarray(heads, dtype=np.float64)
    tails = np.asarray(tails, dtype=np.float64)
    d = tails - heads
    length = np.linalg.norm(d, axis=1)
    if np.any(length < 1e-9):
        raise ProceduralError("a bone has zero length (head equals tail)")
    d = d / length[:, None]
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    theta = 1.0 + y
    theta_alt = x * x + z * z
    safe, critical = 6.1e-3, 2.5e-4
    regular = (theta > safe) | (theta_alt > critical * critical)
    theta = np.where(theta > safe, theta, theta_alt * 0.5 + theta_alt * theta_alt * 0.125)
    theta = np.where(regular, theta, 1.0)
    M = np.zeros((len(d), 4, 4))
    M[:, 0, 0] = 1 - x * x / theta
    M[:, 1, 0] = -x
    M[:, 2, 0] = -x * z / theta
    M[:, 0, 1] = x
    M[:, 1, 1] = y
    M[:, 2, 1] = z
    M[:, 0, 2] = -x * z / theta
    M[:, 1, 2] = -z
    M[:, 2, 2] = 1 - z * z / theta
    irr = ~regular
    if np.any(irr):
        M[irr, :3, :3] = np.diag([-1.0, -1.0, 1.0])
    M[:, :3, 3] = heads
    M[:, 3, 3] = 1.0
    return M


def object_to_local_rotation(rest: np.ndarray, q_object: np.ndarray) -> np.ndarray:
    """Rotation given in object (armature) rest axes -> pose-bone ``rotation_quaternion``.

    ``rest``: ``(b, 4, 4)``; ``q_object``: ``(..., b, 4)``. Returns ``(..., b, 4)`` with
    ``R_local = B^T R_object B`` (``B`` = rest 3x3), i.e. the same rotation about the bone's head
    expressed in the bone's rest frame.
    """
    B = np.asarray(rest)[:, :3, :3]
    R = quat_to_matrix(q_object)
    return matrix_to_quat(np.swapaxes(B, -1, -2) @ R @ B)


def local_to_object_rotation(rest: np.ndarray, q_local: np.ndarray) -> np.ndarray:
    """Inverse of :func:`object_to_local_rotation`: ``R_object = B R_local B^T``."""
    B = np.asarray(rest)[:, :3, :3]
    R = quat_to_matrix(q_local)
    return matrix_to_quat(B @ R @ np.swapaxes(B, -1, -2))


def forward_kinematics(rest: np.ndarray, parents: np.ndarray, q_local: np.ndarray,
                       loc_local: np.ndarray | None = None) -> np.ndarray:
    """Object-space pose matrices (Blender ``PoseBone.matrix``), ``(k, b, 4, 4)``.

    ``rest`` ``(b,4,4)``; ``parents`` ``(b,)`` (-1 root; parents precede children);
    ``q_local`` ``(k,b,4)`` pose-bone rotations; ``loc_local`` ``(k,b,3)`` pose-bone locations
    (in the bone's rest frame) or None.
    """
    rest = np.asarray(rest, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    q_local = np.asarray(q_local, dtype=np.float64)
    k, b = q_local.shape[:2]
    L = np.zeros((k, b, 4, 4))
    L[..., :3, :3] = quat_to_matrix(q_local)
    L[..., 3, 3] = 1.0
    if loc_local is not None:
        L[..., :3, 3] = loc_local
    inv_rest = np.linalg.inv(rest)
    P = np.zeros((k, b, 4, 4))
    for i in range(b):
        p = parents[i]
        if p < 0:
            P[:, i] = rest[i] @ L[:, i]
        else:
            if p >= i:
                raise ProceduralError("bone parents must precede their children")
            P[:, i] = P[:, p] @ (inv_rest[p] @ rest[i]) @ L[:, i]
    return P


def deform_matrices(rest: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Skinning matrices ``pose @ inv(rest)``, ``(k, b, 4, 4)``."""
    return np.asarray(pose) @ np.linalg.inv(np.asarray(rest))


def linear_blend_skin(vertices: np.ndarray, weights: np.ndarray, deform: np.ndarray,
                      chunk: int = 8) -> np.ndarray:
    """Linear blend skinning. ``vertices`` ``(n,3)``, ``weights`` ``(n,b)`` (rows sum to 1),
    ``deform`` ``(k,b,4,4)`` -> ``(k,n,3)``.

    ``posed[f,n,i] = sum_{b,j} (W[n,b] v_h[n,j]) D[f,b,i,j]``: one GEMM ``(n, 4b) @ (4b, 3c)`` per
    chunk of ``c`` frames (``v_h`` = homogeneous vertex).
    """
    V = np.asarray(vertices, dtype=np.float64)
    W = np.asarray(weights, dtype=np.float64)
    D = np.asarray(deform, dtype=np.float64)
    if D.ndim != 4 or D.shape[2:] != (4, 4):
        raise ProceduralError("deform matrices must have shape (k, b, 4, 4)")
    k, b = D.shape[:2]
    n = len(V)
    if W.shape != (n, b):
        raise ProceduralError(f"weights must have shape ({n}, {b}), got {W.shape}")
    Vh = np.concatenate([V, np.ones((n, 1))], axis=1)
    K = (W[:, :, None] * Vh[:, None, :]).reshape(n, b * 4)
    out = np.empty((k, n, 3))
    for s in range(0, k, chunk):
        Dc = D[s : s + chunk, :, :3, :]  # (c, b, 3, 4)
        c = len(Dc)
        Dp = np.transpose(Dc, (1, 3, 0, 2)).reshape(b * 4, c * 3)  # rows (b, j), columns (f, i)
        out[s : s + c] = np.swapaxes((K @ Dp).reshape(n, c, 3), 0, 1)
    return out
