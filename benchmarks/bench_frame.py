"""Benchmark of the simulated bench's per-frame work, against the straightforward computation.

The per-frame work of the free-running bench service
(:mod:`services.bench_service`) without its clock and transport: apply the
decoded commands of the last frame (``Bench.apply(..., frame=f)``), move on
(``Bench.advance()``), and prepare the next frame's slopes
(``Bench.open_loop_measurement`` minus ``Bench.mirror_slopes``, cast to
float32), as ``BenchService._take_arrivals`` and ``_prepare`` do.

The baseline (:class:`StraightforwardFrame`) is the computation the bench
made before the open-loop table, noise pool and in-place mirror operators: per
frame a bilinear gather of every plate's slope fields, a generator call for
the noise, the mirrors' slopes as fresh arrays (dense woofer response,
Fried differences of the tweeter, tip/tilt), and masking at every use. It
reads the same precomputed plates and responses as the bench, so both compute
the same slopes up to the noise realisation; that is checked (noise off)
before anything is timed.

The wire codecs the service also runs per frame (``decode_commands``,
``encode_slopes``, ``restamp_slopes``) are timed separately.

Usage::

    python benchmarks/bench_frame.py                  # paper.toml (N = 36) and circular48.toml (N = 48)
    python benchmarks/bench_frame.py --frames 5000 --repeats 5

Prints p50 / p99 per frame (microseconds, wall clock) for both paths,
interleaved in blocks so that load on a shared machine hits both alike, the
best block's mean CPU time per frame (the thread's own time: what the bench
costs a core), and the memory of the new path's tables.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections import deque
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from bench_sim.bench import Bench  # noqa: E402
from services.assembly import build_bench  # noqa: E402
from bench_sim.mirrors import fried_slopes  # noqa: E402
from services import wire  # noqa: E402
from services.config import load_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("configs/paper.toml", "configs/circular48.toml")


class StraightforwardFrame:
    """The bench's per-frame work computed the obvious way, from a :class:`Bench`'s precomputed parts."""

    def __init__(self, bench: Bench) -> None:
        self.b = bench
        self.n = bench.n
        self.ap = bench.aperture
        self.rng = np.random.default_rng(np.random.SeedSequence([bench.config.bench.wfs.seed, 0x5EED]))
        self.frame = 0
        self.pending: deque = deque()
        z = np.zeros((self.n, self.n))
        self.dm_sx, self.dm_sy = z, z.copy()
        self.pair = np.empty((2, self.n, self.n), dtype=np.float32)

    @staticmethod
    def _clip(c, stroke: float):
        c = np.asarray(c, dtype=float)
        if not np.all(np.isfinite(c)):
            raise ValueError("command contains NaN or inf")
        int((np.abs(c) > stroke).sum())
        return np.clip(c, -stroke, stroke)

    def apply(self, woofer, tweeter, tip_tilt, frame: int) -> None:
        b = self.b
        w = self._clip(np.asarray(woofer).ravel(), b.woofer.stroke_nm)
        t = self._clip(tweeter, b.tweeter.stroke_nm)
        p = self._clip(np.asarray(tip_tilt).ravel(), b.tip_tilt.stroke_nm)
        ws = (w @ b.woofer._resp).reshape(2, self.n, self.n)
        tx, ty = fried_slopes(t)
        px, py = float(p[0]), float(p[1])
        active = max(frame + b.delay_frames, self.frame + 1)
        while self.pending and self.pending[-1][0] >= active:
            self.pending.pop()
        self.pending.append((active, w, t, p, ws[0] + tx + px, ws[1] + ty + py))

    def advance(self) -> None:
        self.frame += 1
        while self.pending and self.pending[0][0] <= self.frame:
            _, _, _, _, self.dm_sx, self.dm_sy = self.pending.popleft()

    def open_loop(self, frame: int, noise: bool = True):
        sx = np.zeros((self.n, self.n))
        sy = np.zeros((self.n, self.n))
        for plate in self.b.atmosphere._active():
            ax, ay = plate.slopes(frame)
            sx += ax
            sy += ay
        sx = sx * self.ap
        sy = sy * self.ap
        rms = self.b.slope_noise_rms
        if noise and rms != 0.0:
            v = self.rng.standard_normal((2, self.n, self.n))
            v *= self.ap
            v = v * rms
            sx += v[0]
            sy += v[1]
        return sx, sy

    def prepare(self, noise: bool = True) -> np.ndarray:
        ox, oy = self.open_loop(self.frame, noise)
        mx, my = self.dm_sx * self.ap, self.dm_sy * self.ap
        np.subtract(ox, mx, out=self.pair[0], casting="same_kind")
        np.subtract(oy, my, out=self.pair[1], casting="same_kind")
        return self.pair

    def slopes64(self) -> np.ndarray:
        """The noise-free slopes of the current frame in float64 (for the agreement check)."""
        ox, oy = self.open_loop(self.frame, noise=False)
        return np.stack([ox - self.dm_sx * self.ap, oy - self.dm_sy * self.ap])


class FastFrame:
    """The same work through the bench's own methods, with the service's buffers."""

    def __init__(self, bench: Bench) -> None:
        self.b = bench
        n = bench.n
        self.open_loop = np.empty((2, n, n))
        self.mirrors = np.empty((2, n, n))
        self.pair = np.empty((2, n, n), dtype=np.float32)

    @property
    def frame(self) -> int:
        return self.b.frame

    def apply(self, woofer, tweeter, tip_tilt, frame: int) -> None:
        self.b.apply(woofer, tweeter, tip_tilt, frame=frame)

    def advance(self) -> None:
        self.b.advance()

    def prepare(self) -> np.ndarray:
        b = self.b
        b.open_loop_measurement(b.frame, out=self.open_loop)
        b.mirror_slopes(out=self.mirrors)
        np.subtract(self.open_loop, self.mirrors, out=self.pair, casting="same_kind")
        return self.pair

    def slopes64(self) -> np.ndarray:
        self.prepare()
        return self.open_loop - self.mirrors


def commands(bench: Bench, count: int, seed: int = 0):
    """Decoded commands messages as the service gets them (float32 on the wire, a few clips)."""
    rng = np.random.default_rng(seed)
    n, a = bench.n, bench.woofer.n_actuators
    out = []
    for f in range(count):
        w = (rng.standard_normal(a) * 300).astype(np.float32)
        t = (rng.standard_normal((n, n)) * 60).astype(np.float32)
        tt = (rng.standard_normal(2) * 20).astype(np.float32)
        t[0, 0] = 2 * bench.tweeter.stroke_nm  # one clipped actuator: the clip branch is timed too
        out.append(wire.encode_commands(f, w, t, tt, controller="bench"))
    return [wire.decode_commands(p, n, a) for p in out], out


def check_equal(bench: Bench) -> float:
    """Max difference (nm/subap, float64) between the two paths over 700 frames with the noise off."""
    noise = bench.noise
    saved = noise.slope_noise_rms
    noise.slope_noise_rms = 0.0
    try:
        bench.reset()
        ref, new = StraightforwardFrame(bench), FastFrame(bench)
        msgs, _ = commands(bench, 64, seed=1)
        worst = 0.0
        for i in range(700):
            m = msgs[i % len(msgs)]
            for path in (ref, new):
                if i:
                    path.apply(m.woofer, m.tweeter, m.tip_tilt, frame=path.frame)
                    path.advance()
            worst = max(worst, float(np.abs(ref.slopes64() - new.slopes64()).max()))
    finally:
        noise.slope_noise_rms = saved
        bench.reset()
    return worst


def time_frames(path, msgs, frames: int) -> tuple[np.ndarray, float]:
    """Per-frame wall time (us) of apply + advance + prepare, back to back, and the block's CPU time
    per frame (us; the thread's own time, so time lost to other processes on a shared machine is out)."""
    perf = time.perf_counter_ns
    out = np.empty(frames)
    k = len(msgs)
    cpu0 = time.thread_time_ns()
    for i in range(frames):
        m = msgs[i % k]
        t0 = perf()
        path.apply(m.woofer, m.tweeter, m.tip_tilt, path.frame)
        path.advance()
        path.prepare()
        out[i] = perf() - t0
    return out / 1e3, (time.thread_time_ns() - cpu0) / 1e3 / frames


def time_codecs(bench: Bench, payloads, frames: int) -> dict[str, np.ndarray]:
    n, a = bench.n, bench.woofer.n_actuators
    perf = time.perf_counter_ns
    pair = np.zeros((2, n, n), dtype=np.float32)
    res = {"decode_commands": np.empty(frames), "encode_slopes": np.empty(frames), "restamp_slopes": np.empty(frames)}
    k = len(payloads)
    for i in range(frames):
        t0 = perf()
        wire.decode_commands(payloads[i % k], n, a)
        t1 = perf()
        msg = bytearray(wire.encode_slopes(i, pair[0], pair[1], t_ns=time.time_ns()))
        t2 = perf()
        wire.restamp_slopes(msg)
        t3 = perf()
        res["decode_commands"][i] = t1 - t0
        res["encode_slopes"][i] = t2 - t1
        res["restamp_slopes"][i] = t3 - t2
    return {k: v / 1e3 for k, v in res.items()}


def pct(a: np.ndarray) -> str:
    return f"{np.percentile(a, 50):7.1f} {np.percentile(a, 99):7.1f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), help="scenarios (default: paper.toml, circular48.toml)")
    ap.add_argument("--frames", type=int, default=3000, help="timed frames per block (default 3000)")
    ap.add_argument("--repeats", type=int, default=3, help="blocks per path, interleaved (default 3)")
    args = ap.parse_args(argv)
    print(f"# bench_frame: python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.machine()}, load {os.getloadavg()[0]:.2f}")
    for name in args.configs:
        cfg = load_config(ROOT / name if not Path(name).is_absolute() else name)
        bench = build_bench(cfg, camera=False)
        worst = check_equal(bench)
        if worst > 1e-6:
            print(f"{name}: the two paths disagree by {worst:.3g} nm/subap", file=sys.stderr)
            return 1
        msgs, payloads = commands(bench, 256)
        old, new = StraightforwardFrame(bench), FastFrame(bench)
        time_frames(old, msgs, 300)  # warm-up
        time_frames(new, msgs, 300)
        t_old, t_new, c_old, c_new = [], [], [], []
        for _ in range(args.repeats):
            for path, t, c in ((old, t_old, c_old), (new, t_new, c_new)):
                wall, cpu = time_frames(path, msgs, args.frames)
                t.append(wall)
                c.append(cpu)
        t_old, t_new = np.concatenate(t_old), np.concatenate(t_new)
        codecs = time_codecs(bench, payloads, args.frames)
        atm = bench.atmosphere
        table = (f"open-loop table {atm.table_frames} frames, {atm.table_nbytes / 2**20:.1f} MiB"
                 if atm.table_frames else "no open-loop table (gathered per frame)")
        print(f"\n{name}: N = {bench.n}, {int(bench.aperture.sum())} subapertures; {table}; "
              f"noise pool {bench.noise.nbytes / 2**20:.1f} MiB; paths agree to {worst:.1e} nm/subap (noise off)")
        print(f"  {'per frame (us)':38s}     p50     p99  cpu (best block mean)")
        print(f"  {'straightforward apply+advance+prepare':38s} {pct(t_old)} {min(c_old):7.1f}")
        print(f"  {'bench (table, pool, in place)':38s} {pct(t_new)} {min(c_new):7.1f}")
        print(f"  {'speed-up (p50)':38s} {np.percentile(t_old, 50) / np.percentile(t_new, 50):7.2f}")
        for k, v in codecs.items():
            print(f"  {'wire.' + k + ' (not in the above)':38s} {pct(v)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
