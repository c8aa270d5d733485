"""Run CalculiX (``ccx``) on a deck and read its ``.dat`` print output.

Used by the CalculiX cross-check tests and benchmarks; CalculiX itself is an
external program (Debian package ``calculix-ccx``).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np

from kneeprep.errors import KneeprepError

_HEADER = re.compile(r"^\s*(?P<what>[a-z][a-z ]*?)\s*\((?P<comps>[^)]*)\)\s+for set\s+(?P<set>\S+)\s+and time\s+(?P<t>\S+)")


class CalculixError(KneeprepError):
    """ccx failed or printed an error."""


def run_ccx(inp: str | os.PathLike, timeout: float = 120.0, threads: int = 1, ccx: str | None = None) -> Path:
    """Run ``ccx`` on ``inp`` in its directory.

    Parameters
    ----------
    inp : path-like
        The ``.inp`` deck.
    timeout : float, s
    threads : int
        OMP_NUM_THREADS for ccx.
    ccx : str, optional
        Executable (default: ``ccx`` on PATH).

    Returns
    -------
    Path of the ``.dat`` file.

    Raises
    ------
    CalculixError
        ccx missing, non-zero exit, ``*ERROR`` in its output, or no ``.dat`` written.
    """
    exe = ccx or shutil.which("ccx")
    if not exe:
        raise CalculixError("CalculiX (ccx) is not on PATH")
    inp = Path(inp).resolve()
    job = inp.with_suffix("")
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), CCX_NPROC_EQUATION_SOLVER=str(threads))
    try:
        proc = subprocess.run([exe, "-i", job.name], cwd=inp.parent, capture_output=True, text=True,
                              timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise CalculixError(f"{inp}: ccx did not finish within {timeout} s") from None
    out = proc.stdout + proc.stderr
    (inp.parent / (job.name + ".ccx.log")).write_text(out)
    errors = [ln.strip() for ln in out.splitlines() if "*ERROR" in ln]
    if proc.returncode != 0 or errors:
        tail = "\n".join(errors[:5] or out.strip().splitlines()[-10:])
        raise CalculixError(f"{inp}: ccx failed (exit {proc.returncode}):\n{tail}")
    dat = job.with_suffix(".dat")
    if not dat.is_file():
        raise CalculixError(f"{inp}: ccx wrote no .dat file")
    return dat


def read_dat(path: str | os.PathLike) -> dict:
    """Parse the ``*NODE PRINT`` / ``*EL PRINT`` blocks of a ccx ``.dat`` file.

    Returns
    -------
    dict mapping ``(quantity, set name)`` (e.g. ``("displacements", "KP_REF_NODES")``,
    quantity as ccx prints it, set name upper-case) to a list of
    ``(time, {id: (k,) float array})`` in file order.
    """
    out: dict = {}
    cur = None
    for line in Path(path).read_text().splitlines():
        m = _HEADER.match(line)
        if m:
            cur = {}
            key = (m.group("what").strip(), m.group("set").upper())
            out.setdefault(key, []).append((float(m.group("t")), cur))
            continue
        s = line.split()
        if cur is not None and s:
            try:
                cur[int(s[0])] = np.array([float(x) for x in s[1:]])
            except ValueError:
                cur = None
    return out


def at_time(blocks: list, time: float, rtol: float = 1e-6) -> dict:
    """The last block of ``blocks`` (from :func:`read_dat`) printed at ``time``."""
    hits = [b for t, b in blocks if abs(t - time) <= rtol * max(1.0, abs(time))]
    if not hits:
        raise KeyError(f"no output at time {time}; times: {[t for t, _ in blocks][-5:]}")
    return hits[-1]
