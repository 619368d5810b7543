"""Frame ranges of the jobs: the one rule for every front end (no bpy)."""
from __future__ import annotations

from .errors import BlenderInputError


def frame_numbers(scene_range, start=None, end=None) -> list:
    """The frames ``start..end`` (both included) as a list of ints.

    scene_range: ``(scene_start, scene_end)``; a bound given as None is the scene's.
    Raises :class:`BlenderInputError` when the range is empty (end before start).
    """
    start = scene_range[0] if start is None else start
    end = scene_range[1] if end is None else end
    if end < start:
        raise BlenderInputError(f"The frame range {start}-{end} is empty")
    return list(range(int(start), int(end) + 1))
