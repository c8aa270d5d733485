"""The bundled explicit solver (docs/solver.md).

Entry points: :func:`kneeprep.solver.run.run_model`,
:func:`kneeprep.solver.run.solve_deck`, :mod:`kneeprep.solver.results_io`.

numba's on-disk cache (``cache=True``) does not notice when a function that
a cached kernel calls changes in *another* file; a stale kernel would then
run old code.  On import we hash the sources of this package and drop the
package's numba cache files when the hash changed.
"""
from __future__ import annotations


def _numba_cache_guard() -> None:
    import hashlib
    from pathlib import Path

    here = Path(__file__).resolve().parent
    cache = here / "__pycache__"
    try:
        h = hashlib.sha256()
        for f in sorted(here.glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
        digest = h.hexdigest()
        stamp = cache / "numba_sources.sha256"
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return
        if cache.is_dir():
            for p in list(cache.glob("*.nbi")) + list(cache.glob("*.nbc")):
                try:
                    p.unlink()
                except OSError:
                    pass
        cache.mkdir(exist_ok=True)
        tmp = cache / f".numba_sources.{__import__('os').getpid()}.tmp"
        tmp.write_text(digest + "\n")
        tmp.replace(stamp)
    except OSError:   # read-only install: numba falls back to its own handling
        pass


_numba_cache_guard()
