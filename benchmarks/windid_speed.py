"""Speed of the slow loop: wind identification + PFC design, and the DARE alone.

Targets (issue 4): identification of 4096 frames at 36x36 plus the coefficient
design for all modes <= 1 s on a 2-core machine; the DARE for all modes alone
<= 100 ms.

Data: a 36-wide window on a 128x128 periodic screen translating at
(0.25, 0) subap/frame, 180 nm rms, 10 nm white noise (generated here, not
timed). Timed: ``identify_wind`` on the half-plane complex64 modes (what the
wind-ID service and recordings hold) and on the (T, N, N) real phase;
``coefficients_from_identification`` (model + DARE + validation incl. the
closed-loop stability check); ``solve_mode_dare`` alone on the same model; and the
vibration path with the tilt POL (the window's mean slopes plus a tip line; the
screen's 512-frame period masked as a reset comb) and the design with its tilt LQG.

BLAS and numba pools are capped to one thread first, as in the wind-ID service
(``services.scheduling.single_threaded_math``), so CPU time is the cost on one core and
wall time is not helped by the second core. Both are printed, with the load average
before and after: on a shared machine the CPU time is the figure to compare.

Run: ``python benchmarks/windid_speed.py [--frames 4096] [--repeat 5]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from pfc_core.kalman import solve_mode_dare
from pfc_core.wind_model import coefficients_from_identification
from pfc_core.windid import identify_wind


def windowed_plate(n: int, frames: int, v, rng, m: int = 128, rms: float = 180.0, noise: float = 10.0) -> np.ndarray:
    f = np.fft.fftfreq(m)
    amp = (f[None, :] ** 2 + f[:, None] ** 2 + 1 / 60.0**2) ** (-11 / 12)
    amp[0, 0] = 0
    screen = np.fft.ifft2(amp * (rng.standard_normal((m, m)) + 1j * rng.standard_normal((m, m)))).real
    spec = np.fft.rfft2(screen * rms / screen.std()).astype(np.complex64)
    fx, fy = np.fft.rfftfreq(m), np.fft.fftfreq(m)
    out = np.empty((frames, n, n))
    for t0 in range(0, frames, 256):
        t = np.arange(t0, min(frames, t0 + 256))[:, None, None]
        rot = np.exp(-2j * np.pi * (fx[None, None, :] * v[0] + fy[None, :, None] * v[1]) * t).astype(np.complex64)
        rows = np.fft.ifft(spec[None] * rot, axis=1)[:, :n, :]
        out[t0 : t0 + t.shape[0]] = np.fft.irfft(rows, n=m, axis=2)[:, :, :n]
    return out + noise * rng.standard_normal(out.shape)


def _time(fn, repeat: int) -> tuple[float, float, float, object]:
    """Median and min wall time, and median CPU time of this process (robust to a shared, loaded machine)."""
    times, cpu, res = [], [], None
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        res = fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(times)), float(np.min(times)), float(np.median(cpu)), res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=4096)
    ap.add_argument("--n", type=int, default=36)
    ap.add_argument("--segment-length", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    from services.scheduling import single_threaded_math

    single_threaded_math()  # as the wind-ID service does before its numerics
    load0 = os.getloadavg()

    rng = np.random.default_rng(0)
    phase = windowed_plate(args.n, args.frames, (0.25, 0.0), rng)
    modes = np.fft.rfft2(phase).astype(np.complex64)
    identify_wind(modes[:1024], segment_length=args.segment_length)  # warm caches (kernel tables)

    tm = _time(lambda: identify_wind(modes, segment_length=args.segment_length), args.repeat)
    tp = _time(lambda: identify_wind(phase, segment_length=args.segment_length), args.repeat)
    res = tm[3]
    td = _time(lambda: coefficients_from_identification(res, 2), args.repeat)
    out = td[3]
    assert out.coefficients is not None, out.reason
    tr = _time(lambda: solve_mode_dare(out.model), args.repeat)

    # the vibration path of pfc reproduce and the runner: the tilt POL searched for lines, the plate's
    # comb (this periodic 128-subap screen repeats every 512 frames) confirmed and masked, a tilt LQG
    tilt = np.stack([np.diff(phase, axis=2).mean(axis=(1, 2)), np.diff(phase, axis=1).mean(axis=(1, 2))], axis=1)
    tilt[:, 0] += 0.5 * np.sqrt(2) * np.cos(2 * np.pi * 0.0731 * np.arange(args.frames))  # between two harmonics
    tt = _time(lambda: identify_wind(modes, segment_length=args.segment_length, tip_tilt_pol=tilt,
                                     plate_length_subap=128), args.repeat)
    res_t = tt[3]
    tdt = _time(lambda: coefficients_from_identification(res_t, 2), args.repeat)
    assert tdt[3].coefficients is not None and tdt[3].coefficients.tip_tilt is not None, tdt[3].reason

    lay = res.layers[0]
    print(f"data: {args.frames} frames, {args.n}x{args.n}, S = {args.segment_length}, windowed plate v = (0.25, 0)")
    print(f"found: v = ({lay.velocity_subap_per_frame[0]:+.4f}, {lay.velocity_subap_per_frame[1]:+.4f}) "
          f"metric {lay.diagnostics.metric:.3f}; load average {load0[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    rows = [
        ("identify_wind (complex64 modes)", tm),
        ("identify_wind (real phase, incl. rfft2)", tp),
        ("coefficients (model+DARE+validate)", td),
        (f"DARE alone ({out.model.n_layers} layers, all modes)", tr),
        ("identify_wind + tilt POL (lines, comb)", tt),
        ("coefficients incl. tilt LQG", tdt),
    ]
    for name, (med, mn, cpu, _) in rows:
        print(f"{name:42s} wall median {1e3 * med:7.1f} ms  min {1e3 * mn:7.1f} ms  cpu {1e3 * cpu:7.1f} ms")
    print(f"{'identification + design (modes)':42s} wall median {1e3 * (tm[0] + td[0]):7.1f} ms  "
          f"min {1e3 * (tm[1] + td[1]):7.1f} ms  cpu {1e3 * (tm[2] + td[2]):7.1f} ms  (target <= 1000 ms)")
    print(f"{'identification + design (modes + tilt POL)':42s} wall median {1e3 * (tt[0] + tdt[0]):7.1f} ms  "
          f"min {1e3 * (tt[1] + tdt[1]):7.1f} ms  cpu {1e3 * (tt[2] + tdt[2]):7.1f} ms  (target <= 1000 ms)")
    print(f"tilt POL: lines {[(v.target, round(v.frequency_cycles_per_frame, 4)) for v in res_t.vibrations]}, "
          f"reset combs {[(round(p, 1), round(sh, 3)) for p, sh in res_t.reset_combs]}")
    print("targets: identification + design <= 1000 ms, DARE <= 100 ms")

if __name__ == "__main__":
    main()
