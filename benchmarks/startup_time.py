"""Start-up time: `pfc bench run --frames 16` and `pfc up` to its first frame, cold and warm.

Cold: an empty numba cache (a first run: every kernel is compiled). Warm: the
same cache again (the kernels load from it). Two kinds of cold start:

* default: a fresh, empty ``NUMBA_CACHE_DIR`` for this checkout;
* ``--clone``: a fresh ``git clone`` of this checkout's HEAD in a temporary
  directory, run from there without ``NUMBA_CACHE_DIR`` (numba's cache then goes
  to the clone's ``pfc_core/__pycache__``), which is what CI and a new user do.

`pfc up` is timed from the launch of the command to the first status line that
shows a frame number (the bench has published frame 0 and the fast loop has
answered it). Besides the wall time the CPU time is printed: for `pfc up` the
CPU of the whole process tree (launcher, services and their children) until
that line, for `pfc bench run` the command's total; and the load average before
each run. On a shared machine the wall time stretches with the load, the CPU
time much less.

    PYTHONPATH=$PWD python benchmarks/startup_time.py [--config configs/paper.toml] [--repeat 2] [--clone]
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _procinfo import cpu_s, descendants  # noqa: E402


def _tree_cpu_s(root: int) -> float:
    """CPU seconds (user + system, own and reaped children's) of ``root`` and its live descendants."""
    return sum(cpu_s(pid) or 0.0 for pid in (root, *descendants(root)))


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def bench_run_s(env: dict, config: str, cwd: Path) -> tuple[float, float]:
    c0, t0 = _children_cpu_s(), time.perf_counter()
    subprocess.run([sys.executable, "-m", "services.cli", "bench", "run", "--config", config, "--frames", "16"],
                   cwd=cwd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, _children_cpu_s() - c0


def up_first_frame_s(env: dict, config: str, cwd: Path) -> tuple[float, float]:
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--config", config, "--duration", "2",
                          "--status-interval", "0.1"], cwd=cwd, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    first = cpu = None
    lines = []
    for line in p.stdout:
        lines.append(line)
        if first is None and re.search(r"\| frame \d+", line):
            first = time.perf_counter() - t0
            cpu = _tree_cpu_s(p.pid)
    p.wait(timeout=300)
    if first is None:
        raise RuntimeError("pfc up showed no frame:\n" + "".join(lines))
    return first, cpu


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--repeat", type=int, default=2, help="warm repetitions (the median is printed)")
    ap.add_argument("--clone", action="store_true", help="cold = a fresh git clone of HEAD, in-tree numba cache")
    a = ap.parse_args()
    for name, fn in (("pfc up, first frame", up_first_frame_s), ("pfc bench run --frames 16", bench_run_s)):
        with tempfile.TemporaryDirectory(prefix="pfc-startup-") as tmp:
            env = dict(os.environ)
            if a.clone:
                cwd = Path(tmp) / "clone"
                subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(REPO), str(cwd)], check=True)
                env.pop("NUMBA_CACHE_DIR", None)
                env["PYTHONPATH"] = str(cwd)
                assert not (cwd / "pfc_core" / "__pycache__").exists()
            else:
                cwd = REPO
                env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba")
            load = os.getloadavg()[0]
            cold, cold_cpu = fn(env, a.config, cwd)
            warm = sorted(fn(env, a.config, cwd) for _ in range(a.repeat))[a.repeat // 2]
            if a.clone:
                shutil.rmtree(cwd, ignore_errors=True)
        print(f"{name:28s} cold {cold:5.1f} s (cpu {cold_cpu:5.1f} s)   warm {warm[0]:5.1f} s (cpu {warm[1]:5.1f} s)"
              f"   load {load:.1f} -> {os.getloadavg()[0]:.1f}  ({a.config}{', fresh clone' if a.clone else ''})",
              flush=True)
    print("targets (issue 10): warm pfc up first frame <= 3 s, warm pfc bench run --frames 16 <= 3 s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
