"""``pfc design lmmse RECORDING --out FILE``: train the flow-following slope predictor from telemetry.

The recording's ``pol_slopes`` stream (measured slopes plus the mirrors' modelled slopes,
written by ``pfc bench run --out``) is what it trains on; without it, the slopes the ``pol``
modes make plus the ``tilt_pol_wfs`` tilt; the wind that steers the
windows is ``--wind`` or, by default, the wind identification of the same POL
(its strongest layer). Heavy imports stay inside the handler.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from services.cli_bench import wind_argument

__all__ = ["register"]


def register(subparsers) -> None:
    design = subparsers.add_parser("design", help="design or train a controller's coefficient file from telemetry")
    dsub = design.add_subparsers(dest="design_command", metavar="KIND")
    design.set_defaults(handler=lambda args: (design.print_help(), 2)[1])
    p = dsub.add_parser(
        "lmmse",
        help="train the flow-following slope predictor (controller kind lmmse) on a recording's POL",
        description="Fit the flow-following slope predictor by ridge least squares on the pseudo-open-loop "
        "telemetry of RECORDING (reset and outlier frames left out) and write its coefficient file, which "
        "`pfc bench run --coefficients FILE` and the fast loop run as kind lmmse.",
    )
    p.add_argument("recording", metavar="RECORDING", help="HDF5 recording with a 'pol' stream (pfc bench run --out)")
    p.add_argument("--out", required=True, metavar="FILE", help="coefficient file to write (services.wire msgpack)")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="configuration of the loop (default: the one stored in the recording)")
    p.add_argument("--wind", type=wind_argument, default=None, metavar="VX,VY",
                   help="wind that steers the windows, subap/frame (default: identified from the POL)")
    p.add_argument("--history", type=int, default=16, metavar="P", help="frames of history p (default: %(default)s)")
    p.add_argument("--ridge", type=float, default=1e-3, help="relative ridge weight (default: %(default)s)")
    p.add_argument("--frames", type=int, default=None, metavar="T", help="use only the last T frames")
    p.add_argument("--version", type=int, default=0, help="version stamped on the coefficient set")
    p.add_argument("--modal-slopes", action="store_true",
                   help="train on the slopes the POL modes make even if the recording has measured POL slopes")
    p.add_argument("--json", action="store_true", help="print the training summary as JSON")
    p.set_defaults(handler=_design_lmmse)


def _design_lmmse(args) -> int:
    import numpy as np

    from services.assembly import lmmse_coefficients
    from services.cli_windid import load_pol
    from services.config import load_config
    from services.recording import open_recording, stream_info
    from services.wire import save_coefficients

    rec = open_recording(args.recording, streams=[])
    cfg = load_config(args.config) if args.config else rec.config()
    pol = np.asarray(load_pol(args.recording, args.frames))
    try:
        stream_info(args.recording, "tilt_pol_wfs")
        tilt = np.asarray(open_recording(args.recording, streams=["tilt_pol_wfs"]).stream("tilt_pol_wfs")[1])
        tilt = tilt[-pol.shape[0]:]
    except (KeyError, ValueError):
        print("pfc design lmmse: the recording has no tilt POL (tilt_pol_wfs); the tilt is taken as zero",
              file=sys.stderr)
        tilt = None
    slopes = None
    if not args.modal_slopes:
        try:
            stream_info(args.recording, "pol_slopes")
            slopes = np.asarray(open_recording(args.recording, streams=["pol_slopes"]).stream("pol_slopes")[1])
            slopes = slopes[-pol.shape[0]:]
        except (KeyError, ValueError):
            print("pfc design lmmse: the recording has no measured POL slopes (pol_slopes); training on the "
                  "slopes the POL modes make", file=sys.stderr)
    wind_source = "given"
    wind = args.wind
    if wind is None:
        from pfc_core.windid import identify_wind

        result = identify_wind(pol, plate_length_subap=cfg.bench.atmosphere.plate_length_subap)
        if result.layers:
            wind = tuple(float(c) for c in result.layers[0].velocity_subap_per_frame)
            wind_source = f"identified (metric {result.layers[0].diagnostics.metric:.2f})"
        else:  # the windows are then not steered: the fit still learns the local flow, a little less well
            wind = (0.0, 0.0)
            wind_source = "none identified: windows not steered"
            print("pfc design lmmse: the wind identification found no layer; windows not steered "
                  "(give --wind VX,VY to steer them)", file=sys.stderr)
    cs = lmmse_coefficients(cfg, pol, tilt, wind, history_frames=args.history, ridge=args.ridge,
                            version=args.version, pol_slopes=slopes,
                            source=f"pfc design lmmse {Path(args.recording).name}, wind {wind} {wind_source}")
    path = save_coefficients(args.out, cs)
    summary = {"file": str(path), "kind": cs.kind, "n": cs.n, "delay_frames": cs.delay_frames,
               "history_frames": cs.history_frames, "classes": cs.n_classes, "slope_source": cs.slope_source,
               "velocity_subap_per_frame": list(wind), "wind": wind_source, "ridge": cs.ridge,
               "training": cs.training}
    if args.json:
        json.dump(summary, sys.stdout, indent=2, default=float)
        print()
    else:
        t = cs.training
        print(f"wrote {path}: lmmse, N = {cs.n}, delay {cs.delay_frames}, p = {cs.history_frames}, "
              f"{cs.n_classes} classes, wind {wind} subap/frame ({wind_source})")
        print(f"  trained on {t['samples_used_frames']} of {t['frames']} frames "
              f"({t['discontinuities']} discontinuities left out) in {t['seconds']:.2f} s; "
              f"held-out relative residual {t['heldout_relative_residual']:.4f}")
    return 0
