"""What jobs need of the live preview, without importing it.

The live preview (``live.py``) runs the transfer pipeline, so the pipeline and the job runner cannot
import the preview without a cycle. They use this module instead: a pause counter (no live solve
while a job steps through frames) and :func:`stop`, which turns a live target off before a job
writes to it. ``live.py`` installs the real stop function when it is imported; before that no
target can be live, so :func:`stop` has nothing to do.
"""
from __future__ import annotations

import contextlib

_state = {"paused": 0, "stop": None}


@contextlib.contextmanager
def paused():
    """No live solve while the block runs (jobs that step through frames: the transfer/bake)."""
    _state["paused"] += 1
    try:
        yield
    finally:
        _state["paused"] -= 1


def is_paused() -> bool:
    return _state["paused"] > 0


def reset():
    """A job that never closed cannot keep Live paused (file load)."""
    _state["paused"] = 0


def install_stop(stop_function):
    """Called by ``live.py``: ``stop_function(obj) -> bool`` turns Live off for ``obj``."""
    _state["stop"] = stop_function


def stop(obj) -> bool:
    """Turn Live off for ``obj`` (True when it was live); see ``live.stop``."""
    return bool(_state["stop"](obj)) if _state["stop"] is not None else False
