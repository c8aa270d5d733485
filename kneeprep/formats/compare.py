"""Field-by-field comparison of two Models (arrays compared by dtype, shape and value).

Dataclass ``==`` does not work on numpy arrays, so round-trip tests and tools
use :func:`model_diff`, which lists every difference with its path.
"""
from __future__ import annotations

import dataclasses

import numpy as np


def model_diff(a, b, path: str = "model") -> list[str]:
    """Differences between two Models (or any nested dataclass/list/dict/array values).

    Parameters
    ----------
    a, b : Model or nested value
    path : str
        Name used as the prefix of each reported difference.

    Returns
    -------
    list of str
        One line per difference, e.g. ``"model.springs[2].stiffness: 10.0 != 11.0"``;
        empty when the two are identical (arrays: same dtype, shape and bit-equal
        values, NaN equal to NaN; Python int and float scalars compare by value,
        since the deck stores float fields as float64).
    """
    out: list[str] = []
    _diff(a, b, path, out)
    return out


def _diff(a, b, path, out):
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        if type(a) is not type(b):
            out.append(f"{path}: type {type(a).__name__} != {type(b).__name__}")
            return
        for f in dataclasses.fields(a):
            _diff(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}", out)
        return
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            out.append(f"{path}: {type(a).__name__} != {type(b).__name__}")
            return
        if a.dtype != b.dtype:
            out.append(f"{path}: dtype {a.dtype} != {b.dtype}")
        elif a.shape != b.shape:
            out.append(f"{path}: shape {a.shape} != {b.shape}")
        elif not np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"):
            out.append(f"{path}: values differ")
        return
    if isinstance(a, dict) and isinstance(b, dict):
        if list(a.keys()) != list(b.keys()):
            out.append(f"{path}: keys {list(a.keys())} != {list(b.keys())}")
            return
        for k in a:
            _diff(a[k], b[k], f"{path}[{k!r}]", out)
        return
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if type(a) is not type(b):
            out.append(f"{path}: {type(a).__name__} != {type(b).__name__}")
            return
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} != {len(b)}")
            return
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", out)
        return
    num = (int, float)
    if (isinstance(a, num) and isinstance(b, num) and not isinstance(a, bool) and not isinstance(b, bool)):
        # a scalar field annotated float may hold an int; compare by value
        if not (a == b or (np.isnan(a) and np.isnan(b))):
            out.append(f"{path}: {a!r} != {b!r}")
        return
    if type(a) is not type(b):
        out.append(f"{path}: type {type(a).__name__} != {type(b).__name__} ({a!r} vs {b!r})")
        return
    if isinstance(a, float) and np.isnan(a) and np.isnan(b):
        return
    if a != b:
        out.append(f"{path}: {a!r} != {b!r}")
