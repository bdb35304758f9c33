"""Benchmark of one fast-loop step, against a straightforward numpy implementation.

The measured step is :meth:`pfc_core.loop.FastLoop.step` as the services build
it (:func:`services.assembly.build_fast_loop`): slopes -> FTR (mod-hud, tip/tilt
managed, sent to the tip/tilt mirror) -> PFC with 3 frozen-flow layers + the
static layer -> position (inverse FFT) -> leak-matched differentiators ->
woofer/tweeter split -> per-DM leaky integrators with clipping, plus the POL and
the tip/tilt loop. The slopes have a varying non-zero mean, so the tilt path
carries a signal.

The baseline computes the same outputs the obvious way: complex ``fft2`` /
``ifft2`` on the full plane, no preallocation, a Python loop over the layers,
fresh arrays everywhere. Both are run on the same slope sequence and their
commands (woofer, tweeter, tip/tilt mirror) and POL are compared (``allclose``)
before anything is timed, for the timed loop and for its woofer-tilt variant.

Usage::

    python benchmarks/fast_loop_step.py               # N = 36, 48, 64, 128; 3000 timed steps each
    python benchmarks/fast_loop_step.py --sizes 36 64 --steps 5000 --repeats 3
    python benchmarks/fast_loop_step.py --kind lmmse --sizes 36 64 --repeats 3   # the flow-following slope predictor

With ``--kind lmmse`` the step is FastLoop.step with the slope predictor (p = 16), once making its
POL slopes from the modes ("modal") and once given the loop's measured POL slopes ("measured", as
in the paper reproduction); the baseline is the same loop built on the numpy path
(``PFC_NO_NUMBA=1``: numpy gather and einsum, float64 FFTs, the general loop path), timed in the
same run, alternating with the compiled one; their commands are compared first. The same compiled
loop with the integrator is timed in each run too: the part of the step that is not the predictor's.

Prints a table of p50 / p99 per step (microseconds) and the speed-up.
Single-threaded by construction (pocketfft with one worker); set
``OPENBLAS_NUM_THREADS=1`` to keep BLAS from spinning threads on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from services.assembly import build_fast_loop, measurement_gain  # noqa: E402
from services.config import PfcConfig  # noqa: E402

WINDS = ((0.25, 0.0, 0.5), (0.0, 0.125, 0.3), (-0.05, 0.05, 0.2))  # (vx, vy, power share): 3 layers


def config_for(n: int) -> PfcConfig:
    return PfcConfig.model_validate(
        {
            "system": {"grid_size": n, "pupil_diameter_subap": float(n), "pupil_shape": "square", "delay_frames": 2},
            "bench": {
                "atmosphere": {
                    "layers": [{"velocity_subap_per_frame": (vx, vy), "power_fraction": p} for vx, vy, p in WINDS]
                }
            },
        }
    )


def full_plane(half: np.ndarray, n: int) -> np.ndarray:
    """Full (…, N, N) array from a Hermitian half plane (…, N, N//2+1)."""
    full = np.zeros(half.shape[:-1] + (n,), dtype=complex)
    full[..., : n // 2 + 1] = half
    k = np.arange(n // 2 + 1, n)
    rows = (-np.arange(n)) % n
    full[..., :, k] = np.conj(half[..., rows[:, None], (n - k)[None, :]])
    return full


class Baseline:
    """The same step, written the obvious way (the reference for correctness and speed)."""

    def __init__(self, loop) -> None:
        n = loop.n
        self.n = n
        ftr = loop.reconstructor
        # mod-hud filters on the full plane, from their definition
        a = 2 * np.pi * np.fft.fftfreq(n)[None, :]
        b = 2 * np.pi * np.fft.fftfreq(n)[:, None]
        gx = np.exp(0.5j * b) * (np.exp(1j * a) - 1)
        gy = np.exp(0.5j * a) * (np.exp(1j * b) - 1)
        gx = np.where(np.isclose(np.abs(b), np.pi), 0, gx)
        gy = np.where(np.isclose(np.abs(a), np.pi), 0, gy)
        g2 = np.abs(gx) ** 2 + np.abs(gy) ** 2
        ok = g2 > 1e-12
        self.hx = np.where(ok, np.conj(gx) / np.where(ok, g2, 1), 0)
        self.hy = np.where(ok, np.conj(gy) / np.where(ok, g2, 1), 0)
        assert np.allclose(full_plane(ftr._h[0], n), self.hx) and np.allclose(full_plane(ftr._h[1], n), self.hy)
        cs = loop.controller.coefficients
        self.alphas = [full_plane(x, n) for x in cs.alphas]
        self.gains = [full_plane(x, n) for x in cs.gains]
        self.mg = full_plane(cs.measurement_gain.astype(complex), n).real
        self.m = cs.delay_frames - 1
        self.s = [np.zeros((n, n), complex) for _ in self.alphas]
        self.e_hist = [np.zeros((n, n), complex) for _ in range(self.m)]
        self.pol_gain = full_plane(measurement_gain(ftr).astype(complex), n).real
        chain = loop.dm_chain
        self.rec = chain.woofer.reconstructor
        self.ifs = chain.woofer.influence_on_grid
        self.tilt_cmds = chain.tilt_commands
        self.lw, self.lt = chain.woofer_leak, chain.tweeter_leak
        self.sw, self.st = chain._woofer.stroke, chain._tweeter.stroke
        self.w = np.zeros(self.rec.shape[0])
        self.t = np.zeros((n, n))
        self.w_prev = np.zeros(self.rec.shape[0])
        self.t_prev = np.zeros((n, n))
        self.tt = np.zeros(2)
        self.ttg, self.ttl = loop.tip_tilt_gain, loop.tip_tilt_leak
        # tip/tilt to its own mirror (as the services build the loop): a plane the FTR's modes never
        # see, so neither the woofer, the tweeter share nor the POL carry it; else to the woofer
        self.mirror = loop.tip_tilt_mirror
        # the mirror also takes back the woofer's mean slopes (precomputed by the loop, per actuator)
        self.woofer_mean_slopes = loop._tt_from_woofer
        self.d_hist = [np.zeros((n, n), complex) for _ in range(loop.delay_frames)]
        self.wcmd_hist = [np.zeros(self.rec.shape[0]) for _ in range(loop.delay_frames)]
        self.tt_hist = [np.zeros(2) for _ in range(loop.delay_frames)]
        # POL terms for the woofer in the modes its compensation does not cover (dense, full plane)
        pm = np.zeros((self.rec.shape[0] + 2, n * (n // 2 + 1)), complex)
        pm[:, loop._pol_index] = loop._pol_matrix.T
        pm = pm.reshape(-1, n, n // 2 + 1)
        self.woofer_pol = full_plane(pm[:-2], n)  # (n_act, N, N)
        self.tilt_pol = full_plane(pm[-2:], n)
        # woofer model on the grid + its WFS compensation patterns, per actuator and per unit tilt
        tw = chain._tw_matrix.reshape(-1, n, n)
        self.tw_w, self.tw_t = tw[:-2], tw[-2:]

    def step(self, sx, sy):
        n = self.n
        tilt = np.array([sx.mean(), sy.mean()])
        r = self.hx * np.fft.fft2(sx - tilt[0]) + self.hy * np.fft.fft2(sy - tilt[1])
        # PFC, one layer at a time
        corr = np.zeros((n, n), complex)
        for i in range(self.m):
            c_i = np.zeros((n, n), complex)
            for a, k in zip(self.alphas, self.gains):
                c_i = c_i + k * a**i
            corr = corr + self.mg * c_i * self.e_hist[i]
        e = r - corr
        self.e_hist = [e] + self.e_hist[:-1] if self.m else []
        d = np.zeros((n, n), complex)
        for j in range(len(self.alphas)):
            self.s[j] = self.alphas[j] * self.s[j] + self.gains[j] * e
            d = d + self.alphas[j] ** self.m * self.s[j]
        # POL with the commands in flight
        pol = (
            r
            + self.pol_gain * self.d_hist[0]
            + np.tensordot(self.wcmd_hist[0], self.woofer_pol, axes=1)
            + self.tt_hist[0][0] * self.tilt_pol[0]
            + self.tt_hist[0][1] * self.tilt_pol[1]
        )
        position = np.fft.ifft2(d).real
        self.tt = self.ttl * self.tt + self.ttg * tilt
        woofer_tt = np.zeros(2) if self.mirror else self.tt
        w_d = self.rec @ position.ravel()
        w_share = w_d + woofer_tt[0] * self.tilt_cmds[0] + woofer_tt[1] * self.tilt_cmds[1]
        t_share = position - np.tensordot(w_d, self.tw_w, axes=1) - np.tensordot(woofer_tt, self.tw_t, axes=1)
        self.w = np.clip(w_share + self.lw * (self.w - self.w_prev), -self.sw, self.sw)
        self.t = np.clip(t_share + self.lt * (self.t - self.t_prev), -self.st, self.st)
        self.w_prev, self.t_prev = w_share, t_share
        self.d_hist = self.d_hist[1:] + [d]
        self.wcmd_hist = self.wcmd_hist[1:] + [self.w.copy()]
        self.tt_hist = self.tt_hist[1:] + [woofer_tt.copy()]
        return self.w, self.t, pol, (self.tt - self.woofer_mean_slopes @ self.w if self.mirror else np.zeros(2))


def slope_sequence(n: int, frames: int, seed: int = 0) -> np.ndarray:
    """Closed-loop-like residual slopes (2, frames, N, N) nm/subap: white, a few nm, plus a tilt.

    Each frame has a mean slope of a few tenths of nm/subap (varying from
    frame to frame) so the tip/tilt path carries a signal. Small enough that
    nothing clips (as in a working loop; the benchmark reports the clip
    counts), so the timed path is the normal one.
    """
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(2, frames, n, n)) * 2.0
    s -= s.mean(axis=(-2, -1), keepdims=True)
    k = np.arange(frames)
    s[0] += (0.3 + 0.2 * np.sin(0.7 * k))[:, None, None]
    s[1] += (-0.2 + 0.15 * np.cos(0.4 * k))[:, None, None]
    return s


def check_same_commands(n: int, frames: int = 64) -> None:
    """The timed loop (tip/tilt mirror) and the woofer-tilt variant both match the baseline."""
    for mirror in (True, False):
        _check_same_commands(n, frames, mirror)


def _check_same_commands(n: int, frames: int, mirror: bool) -> None:
    cfg = config_for(n)
    loop = build_fast_loop(cfg, "pfc", tip_tilt_mirror=mirror)
    assert loop.tip_tilt_mirror == mirror
    base = Baseline(loop)
    slopes = slope_sequence(n, frames, seed=1)
    g = loop.grid
    for i in range(frames):
        out = loop.step(slopes[0, i], slopes[1, i])
        w, t, pol, tt_mirror = base.step(slopes[0, i], slopes[1, i])
        scale = max(np.abs(t).max(), 1.0)
        assert np.allclose(out.woofer_command, w, rtol=1e-9, atol=1e-9 * scale), f"woofer differs at frame {i}"
        assert np.allclose(out.tweeter_command, t, rtol=1e-9, atol=1e-9 * scale), f"tweeter differs at frame {i}"
        assert np.allclose(out.tip_tilt_command, tt_mirror, rtol=1e-9, atol=1e-12), f"tip/tilt differs at frame {i}"
        if mirror and i > 0:
            assert np.abs(out.tip_tilt_command).min() > 0.01, "the tilt path carries no signal"
        half_pol = pol[:, : n // 2 + 1]
        assert np.allclose(np.where(g.piston_mask, 0, out.pol_modes), np.where(g.piston_mask, 0, half_pol),
                           rtol=1e-8, atol=1e-8 * np.abs(half_pol).max()), f"POL differs at frame {i}"


def time_steps(step, slopes, warmup: int, steps: int, after=None) -> np.ndarray:
    """Per-step wall times (ns) of ``step(sx, sy)``; ``after(result)`` runs outside the timed region."""
    clock = time.perf_counter_ns
    frames = slopes.shape[1]
    for i in range(warmup):
        step(slopes[0, i % frames], slopes[1, i % frames])
    out = np.empty(steps, dtype=np.int64)
    for i in range(steps):
        sx = slopes[0, i % frames]
        sy = slopes[1, i % frames]
        t0 = clock()
        res = step(sx, sy)
        out[i] = clock() - t0
        if after is not None:
            after(res)
    return out


def bench_size(n: int, steps: int, warmup: int, repeats: int) -> dict:
    cfg = config_for(n)
    slopes = slope_sequence(n, 64)
    fast_p50, fast_p99, base_p50, base_p99 = [], [], [], []
    stage = None
    for _ in range(repeats):
        loop = build_fast_loop(cfg, "pfc")
        loop.warm_up()  # kernels compiled / loaded from the cache before anything is timed
        base = Baseline(build_fast_loop(cfg, "pfc"))
        tb = time_steps(base.step, slopes, warmup, max(steps // 4, 500))
        stages = np.empty((steps, 5))
        k = iter(range(steps))

        def keep(o):
            stages[next(k)] = o.timings_ns

        tf = time_steps(loop.step, slopes, warmup, steps, after=keep)
        stage = np.median(stages, axis=0) / 1e3
        clips = loop.dm_chain.clip_counts
        if clips["woofer_total"] or clips["tweeter_total"]:
            print(f"warning: N={n}: the DMs clipped during the timed run: {clips}", file=sys.stderr)
        fast_p50.append(np.percentile(tf, 50) / 1e3)
        fast_p99.append(np.percentile(tf, 99) / 1e3)
        base_p50.append(np.percentile(tb, 50) / 1e3)
        base_p99.append(np.percentile(tb, 99) / 1e3)
    return {
        "n": n,
        "fast_p50": fast_p50,
        "fast_p99": fast_p99,
        "base_p50": base_p50,
        "base_p99": base_p99,
        "stages": stage,
    }


class _numpy_path:
    """Within the block, new fast-loop objects take the numpy path (``PFC_NO_NUMBA=1``) when ``on``."""

    def __init__(self, on: bool) -> None:
        self.on = on

    def __enter__(self):
        self.old = os.environ.get("PFC_NO_NUMBA")
        if self.on:
            os.environ["PFC_NO_NUMBA"] = "1"

    def __exit__(self, *exc):
        if self.old is None:
            os.environ.pop("PFC_NO_NUMBA", None)
        else:
            os.environ["PFC_NO_NUMBA"] = self.old


def lmmse_set(n: int, measured: bool, history_frames: int = 16):
    """A flow-following slope predictor (kind ``lmmse``, p = 16, 0.25 subap/frame) for an N x N loop.

    Trained on white POL: the weights' values do not change the cost, only their number does.
    ``measured``: trained on (white) POL slopes, so the loop gives it its measured POL slopes each
    frame (the interaction model, as in the paper reproduction); else it makes them from the modes.
    """
    from services.assembly import lmmse_coefficients

    cfg = config_for(n)
    rng = np.random.default_rng(3)
    half = (n, n // 2 + 1)
    pol = (rng.standard_normal((256, *half)) + 1j * rng.standard_normal((256, *half))) * 30.0
    slopes = rng.standard_normal((256, 2, n, n)).astype(np.float32) * 5.0 if measured else None
    return lmmse_coefficients(cfg, pol, rng.standard_normal((256, 2)), (0.25, 0.0), history_frames=history_frames,
                              ridge=1e-2, pol_slopes=slopes)


def lmmse_loop(n: int, cs, numpy_path: bool):
    """FastLoop (as the services build it) with the slope predictor; ``numpy_path``: everything built
    without the compiled kernels (the numpy baseline)."""
    from pfc_core.lmmse import LmmseController

    with _numpy_path(numpy_path):
        loop = build_fast_loop(config_for(n), LmmseController(cs))
    assert loop.compiled != numpy_path
    return loop


def check_lmmse_paths(n: int, cs, frames: int = 64) -> float:
    """The compiled loop against the numpy one on the same slopes, open loop on a plant-less input:
    the largest command difference relative to the command's RMS (float32 rounding, ~1e-6)."""
    fast, base = lmmse_loop(n, cs, False), lmmse_loop(n, cs, True)
    slopes = slope_sequence(n, frames, seed=1)
    worst = 0.0
    for i in range(frames):
        a = fast.step(slopes[0, i], slopes[1, i])
        b = base.step(slopes[0, i], slopes[1, i])
        for x, y in ((a.tweeter_command, b.tweeter_command), (a.woofer_command, b.woofer_command)):
            worst = max(worst, float(np.abs(x - y).max() / max(np.sqrt(np.mean(y**2)), 1e-30)))
    return worst


def bench_lmmse(n: int, steps: int, warmup: int, repeats: int, measured: bool = False) -> dict:
    """FastLoop.step with the slope predictor: the compiled loop against the numpy path, same run, alternating."""
    cs = lmmse_set(n, measured)
    slopes = slope_sequence(n, 64)
    res = {"n": n, "fast_p50": [], "fast_p99": [], "base_p50": [], "base_p99": [], "fast_ctrl": [], "base_ctrl": [],
           "loop_p50": [], "loop_p99": [], "loop_ctrl": []}
    for _ in range(repeats):
        # "loop": the same compiled loop with the integrator, the part of the step every controller pays
        for name, numpy_path in (("fast", False), ("base", True), ("loop", None)):
            loop = build_fast_loop(config_for(n)) if numpy_path is None else lmmse_loop(n, cs, numpy_path)
            loop.warm_up()
            stages = np.empty((steps, 5))
            k = iter(range(steps))

            def keep(o):
                stages[next(k)] = o.timings_ns

            c0 = time.thread_time_ns()
            t = time_steps(loop.step, slopes, warmup, steps if name != "base" else max(steps // 4, 500), after=keep)
            res.setdefault(f"{name}_cpu", []).append((time.thread_time_ns() - c0) / (t.size + warmup) / 1e3)
            res[f"{name}_p50"].append(np.percentile(t, 50) / 1e3)
            res[f"{name}_p99"].append(np.percentile(t, 99) / 1e3)
            res[f"{name}_ctrl"].append(float(np.median(stages[: t.size, 1])) / 1e3)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[36, 48, 64, 128])
    ap.add_argument("--steps", type=int, default=3000, help="timed steps per size and repeat (>= 2000 recommended)")
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=1, help="independent runs per size (spread on a shared machine)")
    ap.add_argument("--kind", choices=("pfc", "lmmse"), default="pfc",
                    help="controller: pfc (against the numpy baseline above) or lmmse (the compiled loop with "
                         "the slope predictor against the whole loop on the numpy path, in the same run)")
    args = ap.parse_args(argv)

    if args.kind == "lmmse":
        from pfc_core import _kernels

        if not _kernels.enabled():
            print("numba missing or PFC_NO_NUMBA set: nothing to compare the numpy path with", file=sys.stderr)
            return 2
        import numba

        print(f"lmmse (p = 16, 3x3 windows, both axes, 0.25 subap/frame), float32; "
              f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
              f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}")
        # wall clock per step, and the thread's CPU time per step (mean): on a shared machine the
        # first includes the time the loop's thread waited for a core, the second does not
        print("   N | POL slopes | compiled p50 | p99    | cpu    | numpy p50 | p99     | cpu     | p50 ratio | "
              "controller stage p50 (compiled / numpy) us | loop with the integrator p50 (its controller "
              "stage) | compiled p50 per run")
        for n in args.sizes:
            for measured in (False, True):
                worst = check_lmmse_paths(n, lmmse_set(n, measured))
                if worst > 1e-4:
                    print(f"error: N={n}: compiled and numpy commands differ by {worst:.2e} of their RMS",
                          file=sys.stderr)
                    return 1
                r = bench_lmmse(n, args.steps, args.warmup, args.repeats, measured)
                f50, f99, b50, b99, fc, bc, fcpu, bcpu, l50, lc = (np.median(r[k]) for k in (
                    "fast_p50", "fast_p99", "base_p50", "base_p99", "fast_ctrl", "base_ctrl", "fast_cpu", "base_cpu",
                    "loop_p50", "loop_ctrl"))
                runs = ", ".join(f"{x:.1f}" for x in r["fast_p50"])
                print(f"{n:4d} | {'measured' if measured else 'modal':10s} | {f50:12.1f} | {f99:6.1f} | {fcpu:6.1f} | "
                      f"{b50:9.1f} | {b99:7.1f} | {bcpu:7.1f} | {b50 / f50:8.2f}x | {fc:.1f} / {bc:.1f} | "
                      f"{l50:.1f} ({lc:.1f}) | {runs}")
                sys.stdout.flush()
        print("compiled and numpy commands agree (64 frames, relative to their RMS, float32 rounding) before timing")
        return 0

    for n in args.sizes:
        check_same_commands(n)
    print(f"commands identical to the baseline (allclose, 64 frames) at N = {args.sizes}")
    from pfc_core import _kernels

    if _kernels.enabled():
        import numba

        path = f"compiled kernels (numba {numba.__version__})"
    else:
        path = "numpy path (numba missing or PFC_NO_NUMBA=1)"
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} cpus, load {os.getloadavg()[0]:.2f}; fast loop: {path}")
    print()
    print("   N | fast p50 | fast p99 | base p50 | base p99 | p50 ratio | stages p50 (ftr/ctrl/pos/chain) us")
    print("-----+----------+----------+----------+----------+-----------+-----------------------------------")
    for n in args.sizes:
        r = bench_size(n, args.steps, args.warmup, args.repeats)
        f50, f99, b50, b99 = (np.median(r[k]) for k in ("fast_p50", "fast_p99", "base_p50", "base_p99"))
        spread = ""
        if args.repeats > 1:
            spread = f"  (p50 runs: {', '.join(f'{x:.1f}' for x in r['fast_p50'])})"
        st = r["stages"]
        print(f"{n:4d} | {f50:8.1f} | {f99:8.1f} | {b50:8.1f} | {b99:8.1f} | {b50 / f50:8.2f}x | "
              f"{st[0]:.1f} / {st[1]:.1f} / {st[2]:.1f} / {st[3]:.1f}{spread}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
