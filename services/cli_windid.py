"""``pfc windid RECORDING``: Fourier Wind Identification of a recording, offline.

Reads the pseudo-open-loop modes of a recording (:mod:`services.recording`,
stream ``pol``: ``(T, N, N//2+1)`` complex half-plane modes), identifies the
frozen-flow layers (:func:`pfc_core.windid.identify_wind`), prints them,
designs and validates the PFC coefficient set for the recording's loop
(its controlled modes, measurement gain and delay), and with ``--out DIR``
writes

* ``DIR/metric_matching.png`` — the paper's Fig. "metric matching": left, the
  temporal frequency of each mode's strongest peak (white where none); right,
  the modes matching the best layer, red where a possible mode was not
  detected, white where the predicted peak is too close to 0 Hz;
* ``DIR/metric_map.png`` — the metric over velocity space with the layers and a box
  listing the vibration lines and alias counts; beside it, per mode, whether its peaks
  follow a layer, are spatial aliases of one, or both, with the lines' target modes starred;
* ``DIR/coefficients.msgpack`` — the coefficient set (:func:`services.wire.save_coefficients`),
  accepted by ``pfc bench run --coefficients FILE`` and the fast loop;
* ``DIR/windid.json`` — the layers and the design outcome.

Heavy imports happen inside the handler so ``pfc --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["register", "load_pol"]

#: Exit status when the command worked but found no wind (so scripts can tell).
EXIT_NOTHING_FOUND = 1


def register(subparsers) -> None:
    """Add ``windid`` to the ``pfc`` dispatcher."""
    p = subparsers.add_parser(
        "windid",
        help="identify the wind in a recording; write metric/peak maps and a coefficient set",
        description="Fourier Wind Identification of the pseudo-open-loop telemetry in RECORDING "
        "(made by the experiment runner or the recorder service): prints the layers (velocity in "
        "subap/frame, metric, |alpha|, power share), writes the metric-matching figure and the "
        "validated PFC coefficient set.",
    )
    p.add_argument("recording", metavar="RECORDING", help="HDF5 recording with a 'pol' stream")
    p.add_argument("--out", default=None, metavar="DIR", help="write PNGs, coefficients.msgpack and windid.json here")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="configuration of the loop (default: the one stored in the recording)")
    p.add_argument("--segment-length", type=int, default=None, metavar="S",
                   help="Welch segment length in frames (default: windid.segment_length, capped at T/2)")
    p.add_argument("--frames", type=int, default=None, metavar="T", help="use only the last T frames")
    p.add_argument("--version", type=int, default=0, help="version stamped on the coefficient set")
    p.set_defaults(handler=_windid)


def _windid(args) -> int:
    import numpy as np

    from services.assembly import identify_and_design
    from services.config import load_config
    from services.recording import open_recording

    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    rec = open_recording(args.recording, streams=[])  # configuration only: the modes are streamed
    pol = load_pol(args.recording, args.frames)
    cfg = load_config(args.config) if args.config else rec.config()
    result, outcome, _ = identify_and_design(
        cfg, np.asarray(pol), version=args.version, source=f"pfc windid {Path(args.recording).name}",
        segment_length=args.segment_length,
    )
    seg = result.segment_length
    summary = _summary(args.recording, result, outcome, seg)

    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        summary["files"] = {}
        summary["files"]["metric_matching_png"] = str(_plot_matching(result, out / "metric_matching.png"))
        summary["files"]["metric_map_png"] = str(_plot_metric_map(result, out / "metric_map.png"))
        if outcome.coefficients is not None:
            from services.wire import save_coefficients

            summary["files"]["coefficients"] = str(save_coefficients(out / "coefficients.msgpack", outcome.coefficients))
        (out / "windid.json").write_text(json.dumps(summary, indent=2))
        summary["files"]["summary_json"] = str(out / "windid.json")

    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_human(summary)
    return 0 if outcome.coefficients is not None else EXIT_NOTHING_FOUND


def load_pol(path, frames: int | None = None, block_frames: int = 1024):
    """The ``pol`` stream (its last ``frames`` rows) read block by block into one single-precision array.

    The file is never loaded whole: only the result (complex64 modes or
    float32 phase, the precision the identification works in) and one block
    of the file are in memory, whatever precision the recording was written in.
    """
    import numpy as np

    from services.recording import iter_stream, stream_info

    info = stream_info(path, "pol")
    start = 0 if frames is None else max(0, info.n_frames - int(frames))
    dtype = np.complex64 if info.dtype.kind == "c" else np.float32
    out = np.empty((info.n_frames - start, *info.shape), dtype=dtype)
    i = 0
    for _, block in iter_stream(path, "pol", block_frames=block_frames, start=start, dtype=dtype):
        out[i : i + block.shape[0]] = block
        i += block.shape[0]
    return out


def _summary(path, result, outcome, seg) -> dict:
    cs = outcome.coefficients
    return {
        "recording": str(path),
        "frames": int(result.n_frames),
        "grid_size": int(result.n),
        "segment_length": int(seg),
        "found": bool(result.found),
        "message": result.message,
        "layers": [
            {
                "velocity_subap_per_frame": [float(v) for v in L.velocity_subap_per_frame],
                "metric": float(L.diagnostics.metric),
                "n_matched": int(L.diagnostics.n_matched),
                "n_possible": int(L.diagnostics.n_possible),
                "alpha_magnitude": float(L.diagnostics.fitted_alpha_magnitude),
                "power_fraction": float(L.power_fraction),
            }
            for L in result.layers
        ],
        "vibrations": [v.to_dict() for v in result.vibrations],
        "alias_counts": [int(c) for c in result.alias_counts],
        "coefficients": None if cs is None else {
            "version": int(cs.version), "kind": cs.kind, "delay_frames": int(cs.delay_frames), "layers": int(cs.n_layers),
        },
        "design": outcome.reason,
    }


def _print_human(summary: dict) -> None:
    print(f"{summary['recording']}: {summary['frames']} frames, N = {summary['grid_size']}, "
          f"segment {summary['segment_length']}")
    if not summary["layers"]:
        print(summary["message"])
    for i, L in enumerate(summary["layers"]):
        vx, vy = L["velocity_subap_per_frame"]
        print(f"  layer {i}: v = ({_signed(vx, 4)}, {_signed(vy, 4)}) subap/frame  metric {L['metric']:.3f} "
              f"({L['n_matched']}/{L['n_possible']} modes)  |alpha| {L['alpha_magnitude']:.4f}  "
              f"power {L['power_fraction']:.2f}")
    for v in summary.get("vibrations", []):
        print(f"  vibration line: {v['frequency_cycles_per_frame']:.4f} cycles/frame on {v['target']}  "
              f"{v['rms_nm']:.2f} nm rms")
    print(summary["design"])
    for name, f in summary.get("files", {}).items():
        print(f"  wrote {f}")


# --------------------------------------------------------------------------- figures
def _signed(v: float, decimals: int = 3) -> str:
    """``+0.250``; a value that rounds to zero prints ``+0.000``, never ``-0.000``."""
    r = round(float(v), decimals)
    return f"{(r if r != 0 else 0.0):+.{decimals}f}"


def _full_plane(half, n: int, odd: bool = False):
    """``(ks, map)``: the (N, N) map over ascending ``(l, k)`` of a half-plane array (:meth:`FourierGrid.full_plane`).

    ``odd``: the quantity flips sign under conjugation (a peak frequency), so the mirrored
    half shows the partner's value negated instead of conjugated.
    """
    import numpy as np

    from pfc_core.fourier import FourierGrid

    full = FourierGrid(n).full_plane(np.asarray(half), odd=odd)
    return np.arange(-n // 2, n // 2), np.fft.fftshift(full, axes=(-2, -1))


def _plot_matching(result, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap

    from pfc_core.fourier import FourierGrid

    n = result.n
    g = FourierGrid(n)
    ks, fmap = _full_plane(result.dominant_peak_frequency(), n, odd=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), constrained_layout=True)
    ext = (ks[0] - 0.5, ks[-1] + 0.5, ks[0] - 0.5, ks[-1] + 0.5)
    lim = np.nanmax(np.abs(fmap)) if np.isfinite(fmap).any() else 0.5
    cmap = plt.get_cmap("coolwarm").with_extremes(bad="white")
    im = axes[0].imshow(np.ma.masked_invalid(fmap), origin="lower", extent=ext, cmap=cmap, vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=axes[0], label="peak temporal frequency (cycles/frame)")
    axes[0].set_title("detected peaks (white: none)")

    # right panel: 0 not counted (grey), 1 too close to 0 (white), 2 not detected (red), 3 matched;
    # a duplicate entry (k = 0 or N/2, l < 0) shows its partner's status
    countable = (result.counted | g.duplicate_mask) & ~g.nyquist_mask & ~g.piston_mask
    if result.layers:
        v = result.layers[0].velocity_subap_per_frame
        near0 = np.abs(g.frequency(v)) <= result.low_frequency_cut
        cat = np.where(result.best_matched, 3, np.where(near0, 1, 2))
        cat = np.where(countable, cat, 0)
        title = (f"v = ({_signed(v[0])}, {_signed(v[1])}) subap/frame: "
                 f"{100 * result.layers[0].diagnostics.metric:.0f}% of possible modes matched")
    else:
        cat = np.where(countable, 2, 0)
        title = "no layer found"
    _, cmap_full = _full_plane(cat, n)
    colours = ListedColormap(["0.8", "white", "tab:red", "tab:blue"])
    axes[1].imshow(cmap_full, origin="lower", extent=ext, cmap=colours, vmin=-0.5, vmax=3.5)
    axes[1].set_title(title, fontsize=9)
    handles = [plt.Rectangle((0, 0), 1, 1, fc=c, ec="k") for c in ("tab:blue", "tab:red", "white", "0.8")]
    axes[1].legend(handles, ["matched", "not detected", "too close to 0", "not counted"],
                   loc="upper right", fontsize=7, framealpha=0.9)
    for ax in axes:
        ax.set_xlabel("k (x frequency, cycles/aperture)")
        ax.set_ylabel("l (y frequency)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_metric_map(result, path: Path) -> Path:
    """The metric over trial velocities with the layers; beside it, what each mode's peaks were.

    Left: the metric map with the layers marked, and a box listing the vibration lines (target,
    frequency, RMS), the plate-reset combs masked and the alias counts. Right: per mode
    (k, l), whether its peaks follow a layer, are spatial aliases of one (docs/VIBRATIONS.md),
    or both; the lines' target modes are starred with their frequency.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patheffects as pe
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap

    from pfc_core.fourier import FourierGrid

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13.5, 5.8), constrained_layout=True,
                                  gridspec_kw={"width_ratios": [1.15, 1.0]})
    vx, vy = result.vx_grid, result.vy_grid
    dx = (vx[1] - vx[0]) / 2 if vx.size > 1 else 0.5
    im = ax.imshow(np.ma.masked_invalid(result.metric_map), origin="lower", vmin=0, vmax=1, cmap="viridis",
                   extent=(vx[0] - dx, vx[-1] + dx, vy[0] - dx, vy[-1] + dx))
    cb = fig.colorbar(im, ax=ax, shrink=0.85)
    cb.set_label("metric: fraction of possible modes matched", fontsize=11)
    cb.ax.tick_params(labelsize=10)
    outline = [pe.withStroke(linewidth=2, foreground="white")]
    for i, L in enumerate(result.layers):
        v = L.velocity_subap_per_frame
        ax.plot(*v, "+", color="tab:red", ms=16, mew=2.5)
        ax.annotate(f"layer {i}: v = ({_signed(v[0])}, {_signed(v[1])})\nmetric {L.diagnostics.metric:.2f}", v,
                    color="tab:red", xytext=(12, 14 + 34 * i), textcoords="offset points", fontsize=11,
                    fontweight="bold", path_effects=outline,
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="tab:red", alpha=0.85),
                    arrowprops=dict(arrowstyle="-", color="tab:red", lw=1))
    notes = [f"{vb.frequency_cycles_per_frame:.4f} c/f on {_target(vb.target)}, {vb.rms_nm:.2f} nm"
             for vb in result.vibrations]
    text = "vibration lines:\n  " + ("\n  ".join(notes) if notes else "none")
    if result.alias_counts:
        text += "\nalias peaks: " + " / ".join(str(c) for c in result.alias_counts) + " mode(s) per layer"
    for period, share in result.reset_combs:
        text += f"\nplate-reset comb masked on tip/tilt:\n  period {period:.1f} frames ({100 * share:.0f} % of tilt)"
    ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=9, va="bottom", family="monospace",
            bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.5", alpha=0.85))
    ax.set_xlabel("vx [subap/frame]", fontsize=12)
    ax.set_ylabel("vy [subap/frame]", fontsize=12)
    ax.tick_params(labelsize=10)
    ax.set_title("wind identification metric over trial velocities", fontsize=12)

    # right: per mode, 0 no peak / not counted, 1 a layer's peak, 2 a layer's and an alias, 3 an alias only
    n = result.n
    g = FourierGrid(n)
    layer = result.matched.any(axis=0) if result.matched.size else np.zeros(g.half_shape, bool)
    alias = result.alias_peak.any(axis=-1) if result.alias_peak is not None else np.zeros(g.half_shape, bool)
    cat = np.where(layer & alias, 2, np.where(layer, 1, np.where(alias, 3, 0)))
    cat = np.where(g.piston_mask | g.nyquist_mask, 0, cat)
    ks, full = _full_plane(cat, n)
    ext = (ks[0] - 0.5, ks[-1] + 0.5, ks[0] - 0.5, ks[-1] + 0.5)
    colours = ListedColormap(["0.88", "tab:blue", "tab:purple", "tab:orange"])
    ax2.imshow(full, origin="lower", extent=ext, cmap=colours, vmin=-0.5, vmax=3.5)
    for vb in result.vibrations:
        if isinstance(vb.target, str):
            continue
        k0, l0 = vb.target
        for kk, ll in ((k0, l0), (-k0, -l0)):
            if -n // 2 <= kk < n // 2 and -n // 2 <= ll < n // 2:
                ax2.plot(kk, ll, "*", color="tab:red", ms=15, mec="k")
        ax2.annotate(f"line {vb.frequency_cycles_per_frame:.3f} c/f", (k0, l0), xytext=(8, 8),
                     textcoords="offset points", color="tab:red", fontsize=10, fontweight="bold",
                     path_effects=outline)
    handles = [plt.Rectangle((0, 0), 1, 1, fc=c, ec="k") for c in ("tab:blue", "tab:purple", "tab:orange", "0.88")]
    handles.append(plt.Line2D([], [], marker="*", color="tab:red", mec="k", ms=12, ls=""))
    ax2.legend(handles, ["a layer's peak", "a layer's peak and an alias", "an alias peak only", "neither",
                         "vibration line (target)"], loc="upper right", fontsize=8, framealpha=0.9)
    ax2.set_xlabel("k (x frequency, cycles/aperture)")
    ax2.set_ylabel("l (y frequency)")
    ax2.set_title("per mode: layer peaks, spatial aliases, vibration lines", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _target(t) -> str:
    return t if isinstance(t, str) else f"({int(t[0])}, {int(t[1])})"


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="pfc")
    register(parser.add_subparsers(dest="command"))
    a = parser.parse_args()
    sys.exit(a.handler(a))
