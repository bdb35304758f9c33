"""``pfc bench run`` and ``pfc reproduce``: offline experiments on the simulated bench.

Heavy modules (numpy, the bench, matplotlib) are imported inside the handlers
so ``pfc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pfc_core.kinds import CONTROLLER_KINDS

__all__ = ["register"]


def wind_argument(text: str) -> tuple[float, float]:
    """``--wind VX,VY`` (subap/frame) as a pair of floats, or an argparse error that says what is expected."""
    try:
        vx, vy = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--wind expects VX,VY in subap/frame (e.g. 0.25,0), got {text!r}") from None
    return vx, vy


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def register(subparsers) -> None:
    """Add ``bench`` (with ``run``) and ``reproduce`` to the ``pfc`` dispatcher."""
    bench = subparsers.add_parser("bench", help="offline experiments on the simulated bench")
    bsub = bench.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND")
    bench.set_defaults(handler=lambda args: (bench.print_help(), 2)[1])

    run = bsub.add_parser(
        "run",
        help="run one closed loop in this process; write summary.json and telemetry.h5",
        description="Run the simulated bench in closed loop with the project's FastLoop and report "
        "RMS total/residual (nm, WFS-measured and true), Strehl, clipping counts and frames/s.",
    )
    run.add_argument("--config", default="configs/paper.toml", help="TOML scenario (default: %(default)s)")
    run.add_argument("--controller", choices=CONTROLLER_KINDS, default=None,
                     help="controller (default: the kind of --coefficients, else controller.initial of the config)")
    run.add_argument("--wind", type=wind_argument, default=None, metavar="VX,VY",
                     help="override the atmosphere's wind, subap/frame")
    run.add_argument("--filter-wind", type=wind_argument, default=None, metavar="VX,VY",
                     help="wind the PFC filter is built for (default: the true wind)")
    run.add_argument("--delay", type=int, choices=(1, 2, 3), default=None, help="frames of delay (override)")
    run.add_argument("--atmosphere-seed", type=int, default=None, metavar="S",
                     help="seed of the atmosphere's phase screen (override bench.atmosphere.seed)")
    run.add_argument("--frames", type=_positive_int, default=4096, help="frames to run (default: %(default)s)")
    run.add_argument("--coefficients", default=None, metavar="FILE", help="coefficient file (services.wire): PFC, DC-LQG or lmmse; runs its kind")
    run.add_argument("--open-loop", action="store_true", help="leave the loop open (reference for ETFs)")
    run.add_argument("--out", default=None, metavar="DIR", help="write DIR/summary.json and DIR/telemetry.h5")
    run.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    run.add_argument("--no-progress", action="store_true", help="do not show progress on stderr")
    run.set_defaults(handler=_run)

    rep = subparsers.add_parser(
        "reproduce",
        help="re-run the paper's experiments; write REPORT.md, results.json and figures",
        description="Re-run the experiments of Rudy et al. 2015 on the paper's bench scenario and report "
        "each result beside the paper's value.",
    )
    rep.add_argument("--config", default="configs/paper.toml", help="TOML scenario (default: %(default)s)")
    rep.add_argument("--out", default="reproduce-out", metavar="DIR", help="output directory (default: %(default)s)")
    rep.add_argument("--frames", type=_positive_int, default=None, help="frames per run (default 4096; --quick 512)")
    rep.add_argument("--quick", action="store_true", help="short runs and fewer cases (a smoke test, minutes)")
    rep.add_argument("--workers", type=_positive_int, default=None, help="parallel processes (default: CPU count, <= 2)")
    rep.set_defaults(handler=_reproduce)


def _run(args) -> int:
    from services.offline.runner import run_closed_loop
    from services.config import load_config

    cfg = load_config(args.config)
    text = Path(args.config).read_text()
    controller = args.controller
    if not args.no_progress:
        from services.kernel_cache import precompile

        # a first run compiles the kernels (seconds): say so instead of staying silent
        precompile(out=sys.stderr, prefix="pfc bench run")
    coefficients = None
    if args.coefficients:
        from services.wire import load_coefficients

        coefficients = load_coefficients(args.coefficients)
        if controller is None:
            controller = coefficients.kind  # the file says what it is
    if controller is None:
        controller = cfg.controller.initial
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    result = run_closed_loop(
        cfg, controller, wind=args.wind, filter_wind=args.filter_wind, delay_frames=args.delay,
        frames=args.frames, coefficients=coefficients, open_loop=args.open_loop,
        atmosphere_seed=args.atmosphere_seed, keep_pol_slopes=bool(out),  # what pfc design lmmse trains on
        record=(out / "telemetry.h5") if out else None, keep_modes=False,
        progress=False if args.no_progress else None, config_text=text if not (args.wind or args.delay or args.atmosphere_seed is not None) else None,
        label=f"pfc bench run --config {args.config}",
    )
    s = dict(result.summary)
    s["config_file"] = str(args.config)
    if out:
        (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    if args.json:
        json.dump(s, sys.stdout, indent=2)
        print()
    else:
        _print_summary(s, out)
    return 0 if s["stable"] else 1


def _fmt(v, spec=".1f") -> str:
    return "n/a" if v is None else format(v, spec)


def _print_summary(s: dict, out: Path | None) -> None:
    sc = s["scenario"]
    print(f"controller {s['controller']}  delay {sc['delay_frames']} frames  wind "
          f"{[l['velocity_subap_per_frame'] for l in sc['layers']]} subap/frame  ({s['frames']} frames)")
    print(f"  RMS total (WFS)        {_fmt(s['rms_total_wfs_nm'])} nm")
    print(f"  RMS residual (WFS)     {_fmt(s['rms_residual_wfs_nm'])} nm  (quadrature, all frames after "
          f"the first {s['skip_frames']})")
    print(f"    mean per-frame RMS   {_fmt(s['rms_residual_wfs_mean_per_frame_nm'])} nm")
    print(f"    without resets       {_fmt(s['rms_residual_wfs_no_reset_nm'])} nm  "
          f"(+-{s['reset_guard_frames']} frames of {len(s['plate_reset_frames'])} plate reset(s) left out)")
    print(f"  RMS residual (true)    {_fmt(s['rms_residual_true_nm'])} nm")
    print(f"  Strehl peak / Marechal {_fmt(s['strehl_peak'], '.3f')} / {_fmt(s['strehl_marechal'], '.3f')}")
    print(f"  clipping               {s['clip_counts']}")
    print(f"  stable                 {s['stable']}" + (f" (diverged at frame {s['diverged_at_frame']})"
                                                    if s["diverged_at_frame"] is not None else ""))
    print(f"  speed                  {s['frames_per_s']:.0f} frames/s")
    print(f"  software               {s['software_version']}")
    if out:
        print(f"  wrote {out / 'summary.json'} and {out / 'telemetry.h5'}")


def _reproduce(args) -> int:
    from services.offline.reproduce import reproduce

    report = reproduce(args.config, args.out, frames=args.frames, quick=args.quick, workers=args.workers)
    print(f"wrote {report}")
    return 0
