"""Keeping the correspondence in the .blend: ID properties on the scene.

``Correspondence.to_dict()`` is stored under ``scene["deformation_transfer_correspondence"]``
with numpy arrays as ID-property arrays (int64 stored as int32, restored as int64), alongside
metadata about the objects it was fitted for (names, vertex/triangle counts, reference mode).
Nothing is ever refitted on load.
"""
from __future__ import annotations

import numpy as np

from .errors import BlenderInputError

KEY = "deformation_transfer_correspondence"
_ARR = "__ndarray__"


def encode(value):
    """Python/numpy value -> something an ID property accepts (recursive)."""
    if isinstance(value, np.ndarray):
        kind = value.dtype.kind
        flat = value.ravel()
        if kind in "iub":
            if flat.size and (flat.max() > 2**31 - 1 or flat.min() < -2**31):
                raise BlenderInputError("integer array too large to store in the .blend")
            data = flat.astype(np.int32)
        else:
            data = flat.astype(np.float64)
        return {_ARR: data if data.size else [], "shape": list(value.shape), "dtype": value.dtype.str,
                "size": int(flat.size)}
    if isinstance(value, dict):
        return {str(k): encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if all(isinstance(v, (int, float, np.number, bool)) for v in value):
            return encode(np.asarray(value))
        return {"__list__": {str(i): encode(v) for i, v in enumerate(value)}}
    if value is None:
        return {"__none__": 1}
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


def _array(prop, dtype):
    """An ID-property array (int32 'i' or float64 'd', as :func:`encode` stores them) as numpy."""
    return np.array(np.frombuffer(prop, dtype=np.int32 if prop.typecode == 'i' else np.float64))


def decode(prop):
    """Inverse of :func:`encode` for a value read back from ID properties."""
    if hasattr(prop, "keys") and not isinstance(prop, dict):  # an ID-property group (bpy's type)
        keys = set(prop.keys())
        if _ARR in keys:
            shape = tuple(int(s) for s in prop["shape"])
            dtype = np.dtype(str(prop["dtype"]))
            raw = prop[_ARR]
            a = np.zeros(0) if int(prop["size"]) == 0 else _array(raw, dtype)
            return a.astype(dtype).reshape(shape)
        if keys == {"__none__"}:
            return None
        if keys == {"__list__"}:
            d = prop["__list__"]
            return [decode(d[str(i)]) for i in range(len(d))]
        return {k: decode(prop[k]) for k in prop.keys()}
    if isinstance(prop, dict):
        return {k: decode(v) for k, v in prop.items()}
    if isinstance(prop, str):
        return prop
    if hasattr(prop, "to_list"):  # an ID-property array (bpy's type)
        return prop.to_list()
    return prop


def store(scene, corr_dict: dict, meta: dict):
    """Save a correspondence dict (``Correspondence.to_dict()``) and its metadata on ``scene``."""
    scene[KEY] = {"data": encode(corr_dict), "meta": encode(meta)}


def load(scene):
    """``(corr_dict, meta)`` stored on ``scene``, or ``(None, None)`` when there is none."""
    if KEY not in scene.keys():
        return None, None
    prop = scene[KEY]
    return decode(prop["data"]), decode(prop["meta"])


def load_meta(scene):
    """Only the metadata stored with the correspondence (cheap: the arrays are not decoded), or None."""
    if KEY not in scene.keys():
        return None
    return decode(scene[KEY]["meta"])


def clear(scene):
    if KEY in scene.keys():
        del scene[KEY]


def has_correspondence(scene) -> bool:
    return KEY in scene.keys()
