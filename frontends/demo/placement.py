"""Where the demo puts its target in world space (the target's object transform in demo.blend);
no bpy.  Used by the pipeline and by the .blend writer."""
from __future__ import annotations

import numpy as np

TARGET_LOCATION = (0.0, -3.2, 0.0)
TARGET_SCALE = 0.85


def target_to_world(P):
    """(..., 3) target object space -> world."""
    return np.asarray(TARGET_LOCATION) + TARGET_SCALE * np.asarray(P, dtype=np.float64)


def world_to_target(P):
    """(..., 3) world -> target object space."""
    return (np.asarray(P, dtype=np.float64) - np.asarray(TARGET_LOCATION)) / TARGET_SCALE
