"""Named shape keys (blendshapes) as poses for the transfer, and back (no bpy).

A relative shape key ``K`` with relative key ``R`` adds ``value * (K - R)`` to the mesh, so the
pose it shows alone at 1 is ``basis + K - R``.  That pose is what is transferred.  On the target,
the key ``K'`` (relative to ``R'``, the target key of ``R``'s name) is stored as
``K' = P + R' - basis'`` so that, alone at 1, the target shows the transferred pose ``P``.

All coordinates are ``(n, 3)`` / ``(k, n, 3)`` float arrays in one space (Blender: the object's
local space, units of the mesh); names are str.
"""
from __future__ import annotations

import numpy as np

from .errors import DeformationTransferError


class ShapeKeyError(DeformationTransferError):
    """The shape keys cannot be transferred (none chosen, relative-key cycle, counts ...)."""


def relative_order(names, relative, reference):
    """Check the relative-key structure and give the order to write the keys in.

    ``names``: the chosen key names (list of str, unique, the reference key not among them);
    ``relative``: ``{name: relative key name}`` for (at least) every chosen key;
    ``reference``: the reference (Basis) key's name.

    Returns the chosen names in an order where every key comes after the chosen key it is relative
    to (stable: source order otherwise).  Raises :class:`ShapeKeyError` for a key relative to itself
    and for a cycle of relative keys (A -> B -> ... -> A) on the chains of relative keys starting
    at the chosen keys.
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ShapeKeyError("Two chosen shape keys have the same name")
    for n in names:
        r = relative.get(n, reference)
        if n != reference and r == n:
            raise ShapeKeyError(f"The shape key '{n}' is relative to itself: set its relative key "
                                "(Basis, usually)")
    depth = {}
    for start in names:
        path, seen, n = [], set(), start
        while True:
            if n == reference or n not in relative:  # the Basis, or a key outside the map
                d = 0
                break
            if n in depth:
                d = depth[n]
                break
            if n in seen:
                cyc = path[path.index(n):]
                raise ShapeKeyError("The shape keys " + " -> ".join(f"'{c}'" for c in cyc + [n])
                                    + " are relative to each other in a cycle: make one of them "
                                    "relative to the Basis")
            seen.add(n)
            path.append(n)
            n = relative[n]
        for p in reversed(path):
            d += 1
            depth[p] = d
    pos = {n: i for i, n in enumerate(names)}
    return sorted(names, key=lambda n: (depth[n], pos[n]))


def key_poses(basis, keys, relative_keys, weights=None):
    """Poses shown by each key alone at 1: ``basis + weights * (keys - relative_keys)``.

    ``basis`` (n, 3); ``keys`` (k, n, 3); ``relative_keys`` (k, n, 3) (the key each one is relative
    to; the basis itself for keys relative to the Basis); ``weights`` optional (k, n) per-vertex
    factors (a key's vertex group; None = 1 everywhere).  Returns (k, n, 3) float64.
    """
    basis = np.asarray(basis, dtype=np.float64)
    keys = np.asarray(keys, dtype=np.float64)
    rel = np.asarray(relative_keys, dtype=np.float64)
    n = len(basis)
    if basis.ndim != 2 or basis.shape[1] != 3:
        raise ShapeKeyError(f"The basis must have shape (n, 3), got {basis.shape}")
    for what, a in (("shape keys", keys), ("relative keys", rel)):
        if a.ndim != 3 or a.shape[1:] != (n, 3):
            raise ShapeKeyError(f"The {what} have {a.shape[1] if a.ndim == 3 else '?'} vertices, the "
                                f"basis has {n}")
    if len(keys) != len(rel):
        raise ShapeKeyError("Every shape key needs its relative key")
    out = keys - rel
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != out.shape[:2]:
            raise ShapeKeyError(f"Key weights must have shape {out.shape[:2]}, got {w.shape}")
        out *= w[:, :, None]
    out += basis
    if not np.isfinite(out).all():
        raise ShapeKeyError("A shape key contains non-finite coordinates")
    return out


def key_data_for_poses(poses, target_basis, target_relative):
    """Target key data so that each key alone at 1 shows ``poses``: ``poses + relative - basis``.

    ``poses`` (k, n, 3); ``target_basis`` (n, 3); ``target_relative`` (k, n, 3) the target keys they
    are relative to (the basis for keys relative to the Basis).  Returns (k, n, 3) float64.
    """
    poses = np.asarray(poses, dtype=np.float64)
    out = poses + np.asarray(target_relative, dtype=np.float64)
    out -= np.asarray(target_basis, dtype=np.float64)
    return out


def data_checksum(co) -> str:
    """A digest of a key's coordinates ``(n, 3)`` as stored (float32, exact): tells whether a key
    still holds what was written.  Hex string."""
    import hashlib
    a = np.ascontiguousarray(np.asarray(co, dtype=np.float32))
    return hashlib.blake2b(a.tobytes(), digest_size=16).hexdigest()


def affine(matrix, points):
    """Apply a ``(4, 4)`` affine matrix to points ``(..., 3)``; float64 ``(..., 3)``.

    (A stacked ``matmul`` with the 3x3 part: measured faster than one tall ``(N, 3) @ (3, 3)``
    product, which BLAS handles poorly for a 3-wide matrix.)"""
    P = np.asarray(points, dtype=np.float64)
    M = np.asarray(matrix, dtype=np.float64)
    out = P @ M[:3, :3].T
    out += M[:3, 3]
    return out
