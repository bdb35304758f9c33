"""Build numba's on-disk cache of the fast-loop kernels once, visibly, before the services need it.

On a first run (fresh clone, new install, new ``NUMBA_CACHE_DIR``) every
kernel of :mod:`pfc_core._kernels` is compiled: seconds each on a loaded
2-core machine, and every process that builds a fast loop (the bench's FTR,
the fast loop, the wind ID) would compile the same kernels at the same time.
:func:`precompile` does it once in the launching process, with a progress
line, so the services that start afterwards only load the machine code from
the cache (milliseconds). On later runs it costs the cache look-ups only.

Where the cache lives is numba's choice: ``__pycache__`` next to
``pfc_core/_kernels.py`` when that is writable, otherwise numba's user-wide
cache directory (a subdirectory named after the source directory's path);
``NUMBA_CACHE_DIR`` overrides both (e.g. a read-only install or an image that
ships a pre-built cache, see the Dockerfile). numba (0.68) stamps each index
with the SHA-256 of the source file's *content* (not its modification time:
a fresh clone or a reinstall of the same code at the same path finds its
cache) and keys each entry by signature, CPU and the function's bytecode, so
a stale entry is never loaded.

A first run is recognised without importing numba (~0.5 s on an idle machine,
seconds on a loaded one) by reading those indexes (:func:`_cache_missing`): an
index missing, written by another numba version, stamped with another content
of ``_kernels.py`` (an update of the code), or without the layer counts this
configuration needs, means that the services would compile, each on its own
and at once; the launcher then compiles instead, once, with progress.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TextIO

__all__ = ["precompile", "layer_counts"]

#: a kernel that takes longer than this to load was compiled (a cache hit takes milliseconds)
_COMPILED_S = 0.25


def layer_counts(cfg) -> range:
    """Layer counts the fast loop warms up for ``cfg`` (static layer included), as FastLoopService does."""
    most = max(cfg.windid.max_layers, len(cfg.bench.atmosphere.layers)) + 1
    return range(1, most + 1)


def _cache_dirs(py_file: str) -> list[Path]:
    """Where numba looks for the cache of functions defined in ``py_file`` (its locators, in order)."""
    from pfc_core._kernels import cache_dirs

    return [Path(d) for d in cache_dirs(py_file)]


def _installed_numba_version() -> str | None:
    """numba's version from its package metadata (no import of numba), None if not installed."""
    try:
        from importlib.metadata import version

        return version("numba")
    except Exception:  # noqa: BLE001 - not installed, or broken metadata: treat as missing
        return None


def _index_fresh(path: Path, numba_version: str | None, stamp: bytes, layers: Iterable[int]) -> bool:
    """True if numba's index ``path`` is one this numba wrote for this content of the source file
    and holds every layer count in ``layers`` (the ``UniTuple(int64 x L)`` of the layered kernels).

    The index starts with numba's version (a pickled string), then a pickle of
    ``(stamp, overloads)``: the stamp (the source's SHA-256) and the signatures appear in it
    verbatim, so it is read as bytes, without unpickling numba's types.
    """
    import pickle

    try:
        with open(path, "rb") as f:
            version = pickle.load(f)
            data = f.read()
    except (OSError, pickle.UnpicklingError, EOFError, ValueError):
        return False
    if numba_version is not None and version != numba_version:
        return False
    if stamp not in data:
        return False
    return all(f"UniTuple(int64 x {int(n)})".encode() in data for n in layers)


def _cache_missing(kernels, layers: Iterable[int] = ()) -> bool:
    """True if numba's cache cannot serve every kernel: a first run, or a stale cache (everything compiles).

    Reads the directories numba's cache locators use (without importing numba); an index per
    compiled function, ``<module>.<function>-<line>.py<ver>.nbi``, must exist in one of them, be
    fresh (:func:`_index_fresh`: this numba, this content of the kernels' source) and, for the
    layered kernels, hold the default layer count and every count in ``layers``.
    """
    stem = Path(kernels.__file__).stem
    try:
        stamp = hashlib.sha256(Path(kernels.__file__).read_bytes()).digest()
    except OSError:
        return True
    nb_version = _installed_numba_version()
    default = getattr(kernels, "_DEFAULT_LAYERS", None)
    need = {}
    for name, py in kernels._PY.items():
        counts = set(layers) | ({default} if default else set()) if name in kernels.LAYERED else set()
        need[f"{stem}.{py.__name__}-"] = sorted(counts)
    for d in _cache_dirs(kernels.__file__):
        try:
            files = os.listdir(d)
        except OSError:
            continue
        ok = 0
        for prefix, counts in need.items():
            index = [f for f in files if f.startswith(prefix) and f.endswith(".nbi")]
            if any(_index_fresh(Path(d) / f, nb_version, stamp, counts) for f in index):
                ok += 1
        if ok == len(need):
            return False
    return True


def precompile(layers: Iterable[int] = (), out: TextIO | None = None, prefix: str = "pfc",
               *, only_if_missing: bool = True) -> float:
    """Compile (or load from the cache) every kernel; print progress while it compiles.

    Parameters
    ----------
    layers
        Layer counts of the layered kernels to build besides the default.
    out
        Where progress goes (default ``sys.stderr``); nothing is printed when
        everything comes from the cache.
    prefix
        Start of each progress line (the command's name).
    only_if_missing
        Do nothing when numba's cache already serves every kernel (a fresh
        index for each, with the layer counts asked for: a later run, where
        each process loads what it needs by itself, in parallel, faster than
        loading everything here first).

    Returns
    -------
    float
        Seconds spent (import of numba included). 0 when numba is absent or
        ``PFC_NO_NUMBA`` is set.
    """
    from pfc_core import _kernels

    out = sys.stderr if out is None else out
    t0 = time.perf_counter()
    layers = tuple(layers)
    missing = _cache_missing(_kernels, layers)
    if only_if_missing and not missing:
        return time.perf_counter() - t0  # without importing numba
    if not _kernels.enabled():
        return 0.0
    jobs = [(name, None) for name in _kernels.KERNEL_NAMES]
    jobs += [(name, n) for name in _kernels.LAYERED for n in layers]
    announced = False
    if missing:
        announced = True
        print(f"{prefix}: compiling kernels (first run only; cached for later runs) ...", file=out, flush=True)
    tty = hasattr(out, "isatty") and out.isatty()
    for k, (name, n) in enumerate(jobs, 1):
        t = time.perf_counter()
        _kernels.get(name, n)
        if time.perf_counter() - t > _COMPILED_S and k > 1 and not announced:
            announced = True
            print(f"{prefix}: compiling kernels (first run only; cached for later runs) ...", file=out, flush=True)
        if announced:
            label = name if n is None else f"{name}[{n} layers]"
            line = f"{prefix}:   {k}/{len(jobs)} {label} ({time.perf_counter() - t0:.1f} s)"
            print(("\r" + line.ljust(70)) if tty else line, end="" if tty else "\n", file=out, flush=True)
    total = time.perf_counter() - t0
    if announced:
        print(("\n" if tty else "") + f"{prefix}: kernels compiled in {total:.1f} s", file=out, flush=True)
    return total
