"""Deck formats, registered by name and file suffix (meshio style).

>>> from kneeprep import formats
>>> formats.write(model, "case.inp")          # Abaqus, chosen by suffix
>>> formats.write(model, "case.kdeck")        # native HDF5 deck
>>> model = formats.read("case.kdeck")

Modules are imported on first use so ``import kneeprep.formats`` stays light.
"""
from __future__ import annotations

import importlib
import os
from pathlib import Path

from kneeprep.errors import DeckError

#: name -> (module, writer function, reader function or None, suffixes)
FORMATS = {
    "kdeck": ("kneeprep.formats.native", "write_kdeck", "read_kdeck", (".kdeck",)),
    "abaqus": ("kneeprep.formats.abaqus", "write_inp", "read_inp", (".inp",)),
}


def format_for(path: str | os.PathLike, fmt: str | None = None) -> str:
    """The registered format name for ``fmt`` or, if None, for ``path``'s suffix."""
    if fmt is not None:
        if fmt not in FORMATS:
            raise DeckError(f"unknown deck format {fmt!r} (known: {', '.join(FORMATS)})")
        return fmt
    suffix = Path(path).suffix.lower()
    for name, (_, _, _, suffixes) in FORMATS.items():
        if suffix in suffixes:
            return name
    raise DeckError(f"{path}: no deck format for suffix {suffix!r} "
                    f"(known: {', '.join(s for v in FORMATS.values() for s in v[3])})")


def _func(fmt, which):
    mod, w, r, _ = FORMATS[fmt]
    name = w if which == "write" else r
    if name is None:
        raise DeckError(f"format {fmt!r} has no {which}er")
    return getattr(importlib.import_module(mod), name)


def write(model, path, fmt: str | None = None, **kwargs):
    """Write ``model`` to ``path`` in the format named by ``fmt`` or by the suffix."""
    return _func(format_for(path, fmt), "write")(model, path, **kwargs)


def read(path, fmt: str | None = None, **kwargs):
    """Read ``path``: a Model for ``.kdeck``; the keyword structure (dict) for ``.inp``."""
    return _func(format_for(path, fmt), "read")(path, **kwargs)
