"""Deformation transfer carrying an edit of one source frame (thesis 4.4.4); no bpy.

The edit's gradients (source frame P_x -> its edited version, pulled back to the source reference in
"posed" mode) are carried to the target triangles through the correspondence (the average over each
target triangle's pairs; unpaired target triangles keep the identity), applied to the target's
reference frames (``target_frames = E_t V_t``), and the transfer then proceeds from that reference.
An edit that moves nothing gives ``None`` (plain transfer, bit for bit).
"""
import numpy as np
import scipy.sparse as sp

from ..solver.gradients import triangle_frames
from ..solver.mesh import as_triangles, as_vertices
from ..solver.transfer import TransferSolver
from .propagate import (MOVED_TOLERANCE, EditError, as_pose, check_mode, edit_gradients, edited_triangles,
                        moved_vertices)


def transfer_edit_frames(source_reference, source_triangles, target_reference, target_triangles, pairs,
                         source_pose, edited_pose, mode="posed", tolerance=MOVED_TOLERANCE, source_map=None):
    """Target reference frames (m_t, 3, 3) carrying the edit ``source_pose -> edited_pose``.

    source_reference (n_s, 3), source_triangles (m_s, 3), target_reference (n_t, 3),
    target_triangles (m_t, 3); pairs (K, 2) (source_tri, target_tri) or None (identity: same
    triangle count); source_pose / edited_pose (n_s, 3): the source frame and its edit.
    tolerance: vertices that moved by at most ``tolerance * diagonal`` count as unmoved.
    Returns None when the edit moves no vertex (use plain transfer). Rows of untouched target
    triangles are exactly ``triangle_frames(target_reference)``.
    source_map: optional (3, 3) ``s R`` taking the source into the target's frame (see
    ``TransferSolver``); the edit's gradients are then turned into it, ``R E R^T``.
    """
    check_mode(mode)
    Ps = as_vertices(source_reference, "source reference")
    Fs = as_triangles(source_triangles, len(Ps), "source reference")
    Pt = as_vertices(target_reference, "target reference")
    Ft = as_triangles(target_triangles, len(Pt), "target reference")
    Xs = as_pose(source_pose, len(Ps), "source frame")
    Xe = as_pose(edited_pose, len(Ps), "edited source frame")
    moved = moved_vertices(Xs, Xe, tolerance=tolerance)
    if not moved.any():
        return None
    if pairs is None:
        if len(Fs) != len(Ft):
            raise EditError(f"identity correspondence needs the same triangle count (source {len(Fs)}, "
                            f"target {len(Ft)})")
        pairs = np.stack([np.arange(len(Ft)), np.arange(len(Ft))], axis=1)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    pairs = np.unique(pairs, axis=0)
    if len(pairs) and (pairs[:, 0].max() >= len(Fs) or pairs[:, 1].max() >= len(Ft) or pairs.min() < 0):
        raise EditError("a triangle pair is outside the source or target triangles")
    sub, E = edit_gradients(Ps, Fs, Xs, Xe, mode=mode, subset=edited_triangles(Fs, moved))
    if source_map is not None:  # a scaled rotation: R = A / det(A)^(1/3)
        A = np.asarray(source_map, dtype=np.float64)
        R = A / np.cbrt(np.linalg.det(A))
        E = R @ E @ R.T
    # E_t = mean over target t's pairs of E_s (identity for unedited source triangles):
    # E_t = I + mean(E_s - I), computed only where a pair touches an edited source triangle.
    is_sub = np.zeros(len(Fs), dtype=bool)
    is_sub[sub] = True
    where = -np.ones(len(Fs), dtype=np.int64)
    where[sub] = np.arange(len(sub))
    touch = pairs[is_sub[pairs[:, 0]]]
    frames = triangle_frames(Pt, Ft)
    if len(touch) == 0:
        return frames
    counts = np.bincount(pairs[:, 1], minlength=len(Ft)).astype(np.float64)
    dE = (E - np.eye(3))[where[touch[:, 0]]].reshape(len(touch), 9)
    acc = sp.csr_matrix((np.ones(len(touch)), (touch[:, 1], np.arange(len(touch)))),
                        shape=(len(Ft), len(touch))) @ dE
    tt = np.unique(touch[:, 1])
    Et = np.eye(3) + (acc[tt] / counts[tt, None]).reshape(-1, 3, 3)
    frames[tt] = Et @ frames[tt]
    return frames


def transfer_with_edit(source_reference, source_triangles, target_reference, target_triangles, pairs,
                       source_frames, edit_frame, edited_pose, mode="posed", backend="auto", progress=None,
                       tolerance=MOVED_TOLERANCE, motion_scale=1.0, source_map=None):
    """Transfer ``source_frames`` (k, n_s, 3) onto the target, carrying the edit of source frame
    ``edit_frame`` (an index into ``source_frames``) to ``edited_pose`` (n_s, 3). Returns (k, n_t, 3).
    ``motion_scale``: the correspondence's target/source size ratio, or ``source_map`` (3, 3) its
    scaled rotation (``Correspondence.source_map``; see TransferSolver)."""
    X = np.asarray(source_frames, dtype=np.float64)
    if X.ndim != 3:
        raise EditError(f"source frames must have shape (k, n, 3), got {X.shape}")
    if not 0 <= int(edit_frame) < len(X):
        raise EditError(f"edited frame {edit_frame} is outside the animation (frames 0..{len(X) - 1})")
    tf = transfer_edit_frames(source_reference, source_triangles, target_reference, target_triangles, pairs,
                              X[int(edit_frame)], edited_pose, mode=mode, tolerance=tolerance,
                              source_map=source_map)
    solver = TransferSolver(target_reference, target_triangles, pairs, source_vertices=source_reference,
                            source_triangles=source_triangles, target_frames=tf, backend=backend,
                            motion_scale=motion_scale, source_map=source_map)
    return solver.transfer(X, progress=progress)
