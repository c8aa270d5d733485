"""A keyword / data-line parser for Abaqus-style input files (``.inp``), independent of the writer.

``read_inp(path)`` returns every keyword with its parameters and typed data rows (and follows
``*INCLUDE``); ``inp_mesh`` and ``find_keywords`` help to inspect the result.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from kneeprep.errors import DeckError

_INT = re.compile(r"^[+-]?\d+$")


def _value(tok: str):
    t = tok.strip()
    if t == "":
        return None
    if _INT.match(t):
        return int(t)
    try:
        return float(t)
    except ValueError:
        return t


def read_inp(path: str | os.PathLike, _seen: frozenset = frozenset()) -> dict:
    """Parse an Abaqus-style input file into keywords with parameters and data lines.

    Parameters
    ----------
    path : path-like

    Returns
    -------
    dict with
      ``keywords``: list of dicts ``{"keyword": "CONNECTOR ELASTICITY", "params":
      {"NONLINEAR": True, "COMPONENT": "1"}, "data": [[values...], ...], "line": int}``
      (keyword and parameter names upper-case with single spaces; data values int,
      float, str or None for an empty field; ``*HEADING`` data kept as text lines);
      ``comments``: the ``**`` comment lines (without ``**``).

    Element data lines ending with a comma continue on the next line; ``*INCLUDE,
    INPUT=file`` is read in place (path relative to the including file; its keywords keep
    their own line numbers).
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise DeckError(f"{path}: cannot read ({e})") from None
    keywords, comments = [], []
    cur = None
    i = 0
    while i < len(lines):
        raw = lines[i].rstrip()
        lineno = i + 1
        i += 1
        s = raw.strip()
        if not s:
            continue
        if s.startswith("**"):
            comments.append(s[2:].strip())
            continue
        if s.startswith("*"):
            while s.endswith(",") and i < len(lines):  # keyword line continuation
                s += " " + lines[i].strip()
                i += 1
            parts = [p.strip() for p in s[1:].split(",")]
            kw = " ".join(parts[0].upper().split())
            params = {}
            for p in parts[1:]:
                if not p:
                    continue
                if "=" in p:
                    k, v = p.split("=", 1)
                    params[" ".join(k.upper().split())] = v.strip()
                else:
                    params[" ".join(p.upper().split())] = True
            if kw == "INCLUDE" and "INPUT" in params:
                inc = (path.parent / params["INPUT"]).resolve()
                if inc in _seen:
                    raise DeckError(f"{path}:{lineno}: *INCLUDE loop through {inc}")
                sub = read_inp(inc, _seen=_seen | {path.resolve()})
                keywords += sub["keywords"]
                comments += sub["comments"]
                cur = None
                continue
            cur = {"keyword": kw, "params": params, "data": [], "line": lineno}
            keywords.append(cur)
            continue
        if cur is None:
            raise DeckError(f"{path}:{lineno}: data line before any keyword: {s[:60]!r}")
        if cur["keyword"] == "HEADING":
            cur["data"].append(s)
            continue
        if cur["keyword"] == "ELEMENT":
            while s.endswith(",") and i < len(lines) and not lines[i].lstrip().startswith("*"):
                s += " " + lines[i].strip()
                i += 1
            s = s.rstrip(",")
        cur["data"].append([_value(t) for t in s.split(",")])
    return {"keywords": keywords, "comments": comments}


def inp_mesh(parsed: dict) -> tuple[dict, dict]:
    """Nodes and elements of a parsed deck.

    Returns
    -------
    nodes : dict node id -> (3,) float
    elements : dict element type -> list of (elset or None, element id, [node ids])
    """
    nodes, elements = {}, {}
    for kw in parsed["keywords"]:
        if kw["keyword"] == "NODE":
            for row in kw["data"]:
                nodes[row[0]] = np.array(row[1:4], float)
        elif kw["keyword"] == "ELEMENT":
            t = kw["params"]["TYPE"].upper()
            for row in kw["data"]:
                elements.setdefault(t, []).append((kw["params"].get("ELSET"), row[0], [x for x in row[1:] if x is not None]))
    return nodes, elements


def find_keywords(parsed: dict, keyword: str, **params) -> list[dict]:
    """Keyword blocks named ``keyword`` whose parameters include ``params`` (values compared
    case-insensitively)."""
    kw = " ".join(keyword.upper().split())
    out = []
    for k in parsed["keywords"]:
        if k["keyword"] != kw:
            continue
        if all(str(k["params"].get(p.upper().replace("_", " "), "")).upper() == str(v).upper()
               for p, v in params.items()):
            out.append(k)
    return out
