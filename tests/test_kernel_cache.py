"""services.kernel_cache recognises a cache numba cannot serve (first run, stale, missing layer counts)
without importing numba, on a real numba cache of a small kernel module."""

from __future__ import annotations

import importlib.util
import os
import sys

import pytest

from services import kernel_cache

numba = pytest.importorskip("numba")

SOURCE = '''
def _f(x):
    return x + 1.0


def _g(x, layers):
    return x * len(layers)


_PY = {"f": _f, "g": _g}
LAYERED = ("g",)
_DEFAULT_LAYERS = 2
'''


def _load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _compile(mod, layers):
    t = numba.types
    numba.njit(t.float64(t.float64), cache=True)(mod._f)
    for n in layers:
        numba.njit(t.float64(t.float64, t.UniTuple(t.int64, n)), cache=True)(mod._g)


def test_fresh_stale_and_missing_layer_counts(tmp_path, monkeypatch):
    if "NUMBA_CACHE_DIR" in os.environ:
        monkeypatch.delenv("NUMBA_CACHE_DIR")  # the locators as numba resolved them at import: in-tree
        if numba.config.CACHE_DIR:
            pytest.skip("numba was imported with NUMBA_CACHE_DIR set")
    src = tmp_path / "fake_kernels.py"
    src.write_text(SOURCE)
    mod = _load(src, "fake_kernels_cache_test")
    assert kernel_cache._cache_missing(mod, [3])  # nothing compiled yet: a first run
    _compile(mod, (2, 3))
    assert not kernel_cache._cache_missing(mod, [3])  # both kernels, the default count and 3
    assert kernel_cache._cache_missing(mod, [3, 4])  # a configuration with more layers
    # new content (an update of the code): numba stamps the index with the source's hash
    src.write_text(SOURCE + "\n# changed\n")
    assert kernel_cache._cache_missing(mod, [3])
    src.write_text(SOURCE)  # the same content again (a fresh clone of the same commit): fresh
    assert not kernel_cache._cache_missing(mod, [3])


def test_another_numba_version_is_stale(tmp_path, monkeypatch):
    if numba.config.CACHE_DIR:
        pytest.skip("numba was imported with NUMBA_CACHE_DIR set")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    src = tmp_path / "fake_kernels.py"
    src.write_text(SOURCE)
    mod = _load(src, "fake_kernels_cache_test2")
    _compile(mod, (2,))
    assert not kernel_cache._cache_missing(mod)
    monkeypatch.setattr(kernel_cache, "_installed_numba_version", lambda: "0.0.1")
    assert kernel_cache._cache_missing(mod)


def test_compile_lock_excludes_another_process(tmp_path, monkeypatch):
    """While one process loads or compiles a kernel, another that wants it waits on the same lock file."""
    import subprocess

    from pfc_core import _kernels

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    (d,) = _kernels.cache_dirs()
    assert d.startswith(str(tmp_path))
    probe = ("import fcntl, os, sys; fd = os.open(sys.argv[1], os.O_RDWR)\n"
             "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB); print('free')\n"
             "except BlockingIOError:\n    print('held')\n")
    with _kernels._compile_lock("chain_back"):
        lock = os.path.join(d, "chain_back.compile.lock")
        held = subprocess.run([sys.executable, "-c", probe, lock], capture_output=True, text=True, check=True)
    free = subprocess.run([sys.executable, "-c", probe, lock], capture_output=True, text=True, check=True)
    assert held.stdout.strip() == "held" and free.stdout.strip() == "free"
