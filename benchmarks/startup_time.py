"""Start-up time: `pfc bench run --frames 16` and `pfc up` to its first frame, cold and warm.

Cold: a fresh, empty ``NUMBA_CACHE_DIR`` (a first run: every kernel is
compiled). Warm: the same directory again (the kernels load from the cache).
`pfc up` is timed from the launch of the command to the first status line
that shows a frame number (the bench has published frame 0 and the fast loop
has answered it).

    PYTHONPATH=$PWD python benchmarks/startup_time.py [--config configs/paper.toml] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def bench_run_s(env: dict, config: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "services.cli", "bench", "run", "--config", config, "--frames", "16"],
                   cwd=REPO, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def up_first_frame_s(env: dict, config: str) -> float:
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--config", config, "--duration", "2",
                          "--status-interval", "0.1"], cwd=REPO, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    first = None
    lines = []
    for line in p.stdout:
        lines.append(line)
        if first is None and re.search(r"\| frame \d+", line):
            first = time.perf_counter() - t0
    p.wait(timeout=120)
    if first is None:
        raise RuntimeError("pfc up showed no frame:\n" + "".join(lines))
    return first


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--repeat", type=int, default=2, help="warm repetitions (the median is printed)")
    a = ap.parse_args()
    for name, fn in (("pfc up, first frame", up_first_frame_s), ("pfc bench run --frames 16", bench_run_s)):
        with tempfile.TemporaryDirectory(prefix="pfc-numba-") as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            cold = fn(env, a.config)
            warm = sorted(fn(env, a.config) for _ in range(a.repeat))[a.repeat // 2]
        print(f"{name:28s} cold {cold:5.1f} s   warm {warm:5.1f} s  ({a.config})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
