"""``pfc export aot RECORDING OUT.fits``: a recording in the Adaptive Optics Telemetry format.

The mapping of streams to AOT fields is in :mod:`services.aot_export` and
docs/RECORDING.md. Heavy imports (aotpy, astropy) happen inside the handler.
"""

from __future__ import annotations

__all__ = ["register"]


def register(subparsers) -> None:
    """Add ``export`` (format ``aot``) to the ``pfc`` dispatcher."""
    p = subparsers.add_parser("export", help="convert a recording to another format (aot: Adaptive Optics Telemetry FITS)")
    formats = p.add_subparsers(dest="format", metavar="FORMAT")
    a = formats.add_parser(
        "aot", help="write the recording as an AOT FITS file (aotpy)",
        description="Write RECORDING (HDF5, pfc-recording) as an Adaptive Optics Telemetry FITS file: the system "
        "(Shack-Hartmann WFS, woofer, tweeter, tip/tilt, loop rate and delay) and the slopes, DM commands and "
        "residual modes the recording has.",
    )
    a.add_argument("recording", metavar="RECORDING", help="HDF5 recording")
    a.add_argument("out", metavar="OUT.fits", help="AOT FITS file to write")
    a.add_argument("--overwrite", action="store_true", help="replace OUT.fits if it exists")
    a.set_defaults(handler=_aot)
    p.set_defaults(handler=lambda args: (p.print_help(), 2)[1])


def _aot(args) -> int:
    from services.aot_export import export_aot

    out = export_aot(args.recording, args.out, overwrite=args.overwrite)
    print(f"wrote {out}")
    return 0
