"""Animation editing (thesis ch. 4, Eq. 4.1-4.7): edit one or several frames, every frame follows.

Notation: reference pose P (n, 3), frames P_y (k, n, 3), triangles F (m, 3), edits
{x: P_x^E}. Per triangle i:

* ``E_i``: deformation gradient P_x -> P_x^E (exactly the identity where no vertex of i moved);
* mode "posed" (default): ``E'_i = S_{x,i}^-1 E_i S_{x,i}`` (S_x: gradients P -> P_x, regularised
  inverse where nearly singular), so frame x reproduces P_x^E exactly; mode "reference": the
  thesis as written, ``E' = E`` (the edit acts in the reference pose's space);
* one edit ("frames" formulation, the thesis): reference frames ``R_i = E'_i V_i`` (V_i the
  triangle frames of P), one factorization, every frame y solved with S_y = gradients P -> P_y;
* several edits at keyframes ("folded" formulation): frame y takes the edits blended by time
  between the nearest keyframes (rotation slerped, stretch linear: :class:`.blend.PolarPair`),
  holding the nearest one outside their span; the goal gradient ``S_y E'(y)`` is matched on the
  UNEDITED reference, so the matrix (and its factorization) never changes. With one edit both
  formulations agree exactly when the edited gradients are consistent.
* placement: each rebuilt frame is translated (per connected component) to best match its original
  frame in the least-squares sense over the vertices no edit moved (all of the component's
  vertices when the edits moved every one of them).
"""
import time

import numpy as np
import scipy.sparse as sparse

from ..solver.errors import DeformationTransferError
from ..solver.framed import FramedTransferSolver
from ..solver.gradients import deformation_gradients, invert_frames, triangle_frames
from ..solver.mesh import as_triangles, as_vertices, bounding_box_diagonal
from .blend import PolarPair, keyframe_weights, polar_parts, regularised_inverse

MODES = ("posed", "reference")
FORMULATIONS = ("auto", "frames", "folded")
# A vertex counts as moved by an edit when it moved by more than this fraction of the diagonal.
MOVED_TOLERANCE = 1e-12


class EditError(DeformationTransferError):
    """Bad editing input (vertex counts, frame indices, modes); one line, for the artist."""


def check_mode(mode):
    """``mode`` if it is one of MODES, else EditError."""
    if mode not in MODES:
        raise EditError(f"unknown edit mode {mode!r}; choose 'posed' or 'reference'")
    return mode


def as_pose(X, n, what):
    """X as an (n, 3) float64 pose with finite coordinates, else EditError naming ``what``."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise EditError(f"{what} must be an (n, 3) array of vertices, got shape {X.shape}")
    if len(X) != n:
        raise EditError(f"{what} has {len(X)} vertices but the reference has {n}")
    if not np.isfinite(X).all():
        raise EditError(f"{what} contains non-finite coordinates")
    return X


def moved_vertices(original, edited, diagonal=None, tolerance=MOVED_TOLERANCE):
    """(n,) bool: vertices of ``edited`` (n, 3) that differ from ``original`` (n, 3) by more than
    ``tolerance * diagonal`` (diagonal default: the original's bounding-box diagonal)."""
    original = np.asarray(original, dtype=np.float64)
    edited = np.asarray(edited, dtype=np.float64)
    d = bounding_box_diagonal(original) if diagonal is None else float(diagonal)
    return np.abs(edited - original).max(axis=1) > tolerance * max(d, 1e-300)


def edited_triangles(F, moved):
    """(s,) int64 indices of the triangles with at least one moved vertex."""
    return np.nonzero(np.asarray(moved)[np.asarray(F)].any(axis=1))[0]


def edit_gradients(reference, triangles, original, edited, mode="posed", subset=None, moved=None):
    """Edit gradients of the triangles in ``subset`` (default: those with a moved vertex).

    reference (n, 3) P; original (n, 3) P_x; edited (n, 3) P_x^E. Returns ``(subset (s,),
    E' (s, 3, 3))`` with ``E'`` the gradient P_x -> P_x^E, pulled back to the reference space
    (``S_x^-1 E S_x``) in "posed" mode. Every other triangle's edit is exactly the identity.
    """
    check_mode(mode)
    F = np.asarray(triangles, dtype=np.int64)
    if subset is None:
        if moved is None:
            moved = moved_vertices(original, edited)
        subset = edited_triangles(F, moved)
    Fs = F[subset]
    if len(Fs) == 0:
        return subset, np.zeros((0, 3, 3))
    E = deformation_gradients(original, Fs, edited)
    if mode == "posed":
        S = deformation_gradients(reference, Fs, original)
        E = regularised_inverse(S) @ E @ S
    return subset, E


class EditPropagator:
    """Rebuild every frame of an animation so it carries one or several edits.

    ``EditPropagator(reference (n,3), triangles (m,3), frames (k,n,3) or None, edits={x: edited},
    mode="posed", backend="auto", formulation="auto")``

    edits: ``{frame index x: edited vertices (n, 3)}``; with ``frames=None`` each value must be a
    pair ``(original P_x (n,3), edited (n,3))``. formulation: "frames" (one edit only: reference
    frames ``R = E' V``, the thesis), "folded" (``S_y E'(y)`` on the unedited reference; any number
    of edits), "auto" (frames for one edit, folded for several). tolerance: a vertex counts as
    moved by an edit beyond ``tolerance * diagonal`` (raise it to ~1e-6 for float32 data, e.g. from
    Blender, so rounding noise is not an edit). The system is built and factored
    here (``timings``: gradients, edit, build, factor, setup); :meth:`propagate` solves.
    Raises :class:`EditError` on bad input.
    """

    def __init__(self, reference, triangles, frames=None, edits=None, mode="posed", backend="auto",
                 formulation="auto", tolerance=MOVED_TOLERANCE):
        t_start = time.perf_counter()
        self.timings = {}
        check_mode(mode)
        if formulation not in FORMULATIONS:
            raise EditError(f"unknown formulation {formulation!r}; choose auto, frames or folded")
        P = as_vertices(reference, "reference")
        F = as_triangles(triangles, len(P), "reference")
        self.reference, self.triangles, self.mode = P, F, mode
        self.frames = _checked_frames(frames, len(P))
        keys, originals, editeds = _collected_edits(edits, self.frames, len(P))
        self.keys = keys
        if formulation == "auto":
            formulation = "frames" if len(keys) == 1 else "folded"
        if formulation == "frames" and len(keys) != 1:
            raise EditError("the 'frames' formulation takes exactly one edit; use 'folded' for several")
        self.formulation = formulation
        self._loose_disp = [e - o for o, e in zip(originals, editeds)]
        self._setup_edit_gradients(originals, editeds, tolerance)
        t0 = time.perf_counter()
        target_frames = self._setup_formulation()
        self.timings["edit"] += time.perf_counter() - t0
        self.solver = FramedTransferSolver(P, F, target_frames=target_frames,
                                           subset=self.subset if formulation == "folded" else None,
                                           backend=backend)
        st = self.solver.timings
        self.timings["build"] = st.get("build", 0.0) + st.get("framed_setup", 0.0)
        self.timings["factor"] = st.get("factor", 0.0)
        self.backend = self.solver.backend
        self._setup_placement()
        self.timings["setup"] = time.perf_counter() - t_start
        self.solver.timings.pop("rhs", None)

    def _setup_edit_gradients(self, originals, editeds, tolerance):
        """``moved`` (n,) (any edit), ``subset`` (s,) edited triangles, ``edit_gradients`` E' (j, s,
        3, 3) per key (pulled back to the reference in "posed" mode); timings gradients, edit."""
        P, F, n = self.reference, self.triangles, len(self.reference)
        t0 = time.perf_counter()
        diag = bounding_box_diagonal(P)
        self.diagonal = diag
        moved = [moved_vertices(o, e, diag, tolerance) for o, e in zip(originals, editeds)]
        self.moved = np.logical_or.reduce(moved)
        self.subset = sub = edited_triangles(F, self.moved)
        j = len(self.keys)
        # Gradients of every edit, restricted to the edited triangles, batched over the edits.
        if len(sub):
            Fs = F[sub]
            Os = np.stack(originals)
            S_x = deformation_gradients(P, Fs, Os)                          # (j, s, 3, 3)
            E = deformation_gradients(Os.reshape(-1, 3), _stack_faces(Fs, n, j),
                                      np.stack(editeds).reshape(-1, 3)).reshape(j, len(sub), 3, 3)
        else:
            S_x = E = np.zeros((j, 0, 3, 3))
        self.timings["gradients"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if self.mode == "posed" and len(sub):
            E = np.stack([regularised_inverse(S_x[i]) @ E[i] @ S_x[i] for i in range(j)])
        self.edit_gradients = E  # (j, s, 3, 3) E' per key, subset triangles
        self.timings["edit"] = time.perf_counter() - t0

    def _setup_formulation(self):
        """"frames": the target reference frames R = E' V (returned); "folded": the subset's plain
        operators and the keyframe blends (returns None: the mesh's own frames)."""
        P, F, sub, E = self.reference, self.triangles, self.subset, self.edit_gradients
        if self.formulation == "frames":
            if not len(sub):
                return None
            target_frames = triangle_frames(P, F)
            target_frames[sub] = E[0] @ target_frames[sub]
            return target_frames
        self._inv_sub, _ = invert_frames(triangle_frames(P, F[sub]))
        j = len(self.keys)
        parts = [polar_parts(E[i]) for i in range(j)] if j > 1 else []
        self._blends = [PolarPair(E[i], E[i + 1], parts[i], parts[i + 1]) for i in range(j - 1)]
        return None

    def _setup_placement(self):
        """Placement operator: per component, the mean over its unmoved vertices (all if none)."""
        n = len(self.reference)
        comp = self.solver.components
        self.components = comp
        nc = self.solver.n_components
        sup = comp >= 0
        unmoved_per_comp = np.bincount(comp[sup & ~self.moved], minlength=nc)
        use = sup & (~self.moved | (unmoved_per_comp[np.maximum(comp, 0)] == 0))
        counts = np.bincount(comp[use], minlength=nc).astype(np.float64)
        idx = np.nonzero(use)[0]
        self._place_op = sparse.csr_matrix((1.0 / counts[comp[idx]], (comp[idx], idx)), shape=(nc, n))
        self._loose = np.nonzero(~sup)[0]
        self._w1 = (self._place_op.toarray().ravel() if nc == 1 and not len(self._loose) else None)

    # ------------------------------------------------------------------ blending
    def edit_at(self, y):
        """Blended edit gradients E'(y) (s, 3, 3) of the edited triangles at frame index ``y``."""
        i, j, t = keyframe_weights(self.keys, y)
        if i == j:
            return self.edit_gradients[i]
        return self._blends[i].blend(t)

    def _key_weights(self, y):
        """(j,) weights of every edit at frame y (for loose vertices' displacement)."""
        i, j, t = keyframe_weights(self.keys, y)
        w = np.zeros(len(self.keys))
        w[i] += 1.0 - t
        w[j] += t
        return w

    # ------------------------------------------------------------------ solving
    def propagate(self, frames=None, progress=None, offset=None):
        """Edited frames (k, n, 3) for original frames (k, n, 3) (default: the constructor's).

        Frame index y of ``frames`` takes the edit of keyframe y (blended between keyframes in
        the folded formulation). ``progress(fraction, message)`` may raise to cancel.
        ``offset``: ``frames`` is a batch of the animation starting at frame index ``offset``
        (frame ``i`` of the batch takes the edit of index ``offset + i``), so a long animation can
        be propagated batch by batch with bounded memory; None = ``frames`` is the whole animation.
        """
        X = self.frames if frames is None else np.asarray(frames, dtype=np.float64)
        if X is None:
            raise EditError("no frames to propagate the edit to")
        n = len(self.reference)
        if X.ndim != 3 or X.shape[1:] != (n, 3):
            raise EditError(f"frames must have shape (k, {n}, 3), got {np.shape(X)}")
        if X is not self.frames and not np.isfinite(X).all():
            raise EditError("frames contain non-finite coordinates")
        if offset is None and max(self.keys) >= len(X):
            raise EditError(f"edited frame {max(self.keys)} is outside the animation (frames 0..{len(X) - 1})")
        off = int(offset or 0)
        t0 = time.perf_counter()
        ops = None
        if self.formulation == "folded" and len(self.subset):
            def ops(start, stop):
                K = np.empty((stop - start, len(self.subset), 3, 3))
                for i, y in enumerate(range(start + off, stop + off)):
                    np.matmul(self._inv_sub, self.edit_at(y), out=K[i])
                return K
        st = self.solver.timings
        before = {key: st.get(key, 0.0) for key in ("rhs", "solve", "place")}
        Y = self.solver.solve_framed(X, ops, progress=progress, check=False)
        t1 = time.perf_counter()
        Y = self._place(Y, X, off)
        self.timings["place"] = time.perf_counter() - t1 + st.get("place", 0.0) - before["place"]
        self.timings["rhs"] = st.get("rhs", 0.0) - before["rhs"]
        self.timings["solve"] = st.get("solve", 0.0) - before["solve"]
        self.timings["propagate"] = time.perf_counter() - t0
        self.timings["per_frame"] = self.timings["propagate"] / max(len(X), 1)
        if not np.isfinite(Y).all():  # cannot happen with finite input; never hand out NaN
            raise EditError("the edit produced non-finite coordinates")
        return Y

    def _place(self, Y, X, offset=0):
        comp = self.components
        if self._w1 is not None:
            # One component, no loose vertex (the common case): a weighted mean per frame.
            Y += (np.einsum("n,kna->ka", self._w1, X) - np.einsum("n,kna->ka", self._w1, Y))[:, None, :]
            return Y
        k, n = X.shape[0], X.shape[1]
        D = (X - Y).transpose(1, 0, 2).reshape(n, 3 * k)
        shift = (self._place_op @ D).reshape(-1, k, 3).transpose(1, 0, 2)  # (k, nc, 3)
        sup = comp >= 0
        Y[:, sup] += shift[:, comp[sup]]
        if len(self._loose):
            L = self._loose
            Y[:, L] = X[:, L]
            for y in range(k):
                w = self._key_weights(y + offset)
                Y[y, L] += sum(wj * d[L] for wj, d in zip(w, self._loose_disp) if wj)
        return Y


def _checked_frames(frames, n):
    """None, or the animation (k, n, 3) float64 checked (shape, finite)."""
    if frames is None:
        return None
    fr = np.asarray(frames, dtype=np.float64)
    if fr.ndim != 3 or fr.shape[1:] != (n, 3):
        raise EditError(f"frames must have shape (k, {n}, 3), got {fr.shape}")
    if not np.isfinite(fr).all():
        raise EditError("frames contain non-finite coordinates")
    return fr


def _collected_edits(edits, frames, n):
    """(keys, originals, editeds): the edits ``{frame index: edited (n, 3)}`` (or, without frames,
    ``{index: (original, edited)}``) checked and sorted by frame index; each pose (n, 3) float64."""
    if not edits:
        raise EditError("no edited frame given")
    keys, originals, editeds = [], [], []
    for x in sorted(edits):
        if isinstance(x, (bool, np.bool_)) or int(x) != x:
            raise EditError(f"edited frame {x!r} is not a frame index")
        x = int(x)
        value = edits[x]
        if frames is not None:
            if not 0 <= x < len(frames):
                raise EditError(f"edited frame {x} is outside the animation (frames 0..{len(frames) - 1})")
            orig, ed = frames[x], value
        else:
            if not (isinstance(value, (tuple, list)) and len(value) == 2):
                raise EditError(f"without frames, edit {x} must be a pair (original, edited)")
            orig, ed = value
            orig = as_pose(orig, n, f"original frame {x}")
        keys.append(x)
        originals.append(np.asarray(orig, dtype=np.float64))
        editeds.append(as_pose(ed, n, f"edited frame {x}"))
    return keys, originals, editeds


def _stack_faces(Fs, n, j):
    """Triangles of j stacked copies of an n-vertex mesh (to batch per-edit gradients)."""
    return (Fs[None] + (np.arange(j) * n)[:, None, None]).reshape(-1, 3)


def propagate_edits(reference, triangles, frames, edits, mode="posed", backend="auto", progress=None):
    """One call: ``EditPropagator(...).propagate()`` -> (k, n, 3)."""
    return EditPropagator(reference, triangles, frames, edits, mode=mode, backend=backend).propagate(
        progress=progress)
