"""Fit settings from user options: the one parser behind the command line, the Blender panel and the
headless Blender commands (no bpy).

Front ends hand over what the user typed (``None`` = not given, the :class:`FitSettings` default)
and get a validated :class:`FitSettings` back, or a :class:`CorrespondenceError` with one line.
"""
from __future__ import annotations

import re

from .errors import CorrespondenceError
from .fitting import FitSettings

_SEPARATORS = re.compile(r"[,;\s]+")


def parse_weights(text, label: str = "--w-closest") -> tuple:
    """The closest-point schedule ``"0, 1, 50"`` as a tuple of floats ``(0.0, 1.0, 50.0)``.

    Commas, semicolons and blanks separate the numbers. ``label`` names the option in the message
    of a :class:`CorrespondenceError` raised for text that is not a non-empty list of numbers.
    """
    parts = [p for p in _SEPARATORS.split(str(text).strip()) if p]
    try:
        weights = tuple(float(p) for p in parts)
    except ValueError:
        raise CorrespondenceError(f"{label} expects comma-separated numbers, got '{text}'") from None
    if not weights:
        raise CorrespondenceError(f"{label} expects comma-separated numbers, got nothing")
    return weights


def parse_fit_settings(*, fitted=None, pair_threshold=None, w_smooth=None, w_identity=None, w_closest=None,
                       max_normal_angle_deg=None, align=None, orient=None, settle=None, backend=None,
                       w_closest_label: str = "--w-closest") -> FitSettings:
    """A validated :class:`FitSettings` from the options a user gave; ``None`` keeps the default.

    fitted: "auto" | "source" | "target" (any case). w_closest: the schedule as text
    (:func:`parse_weights`, ``w_closest_label`` names it in errors) or a sequence of numbers.
    The other values are numbers or booleans as in :class:`FitSettings`.
    """
    given = dict(fitted=None if fitted is None else str(fitted).lower(), pair_threshold=pair_threshold,
                 w_smooth=w_smooth, w_identity=w_identity, max_normal_angle_deg=max_normal_angle_deg,
                 align=align, orient=orient, settle=settle, backend=backend)
    kw = {k: v for k, v in given.items() if v is not None}
    if isinstance(w_closest, str):
        kw["w_closest"] = parse_weights(w_closest, w_closest_label)
    elif w_closest is not None:
        kw["w_closest"] = tuple(w_closest)
    for key in ("align", "orient", "settle"):
        if key in kw:
            kw[key] = bool(kw[key])
    return FitSettings(**kw).validated()
