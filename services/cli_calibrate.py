"""``pfc calibrate --out FILE``: measure the mirrors' interaction model and write the file the loop loads.

Over the running system (default): the CLI asks the fast loop (``control/calibrate``, an
operator's request) to run the poke plan of ``[calibration]``; the fast loop opens the loop,
puts the poke commands itself (only it may put ``dm/commands``), decodes the slopes, restores
the loop's state and hands back the decoded responses, which the CLI fits and writes. With
``--offline`` the same plan runs against the bench twin through the same FastLoop code, in this
process (:func:`services.offline.calibrate.calibrate_offline`). The file is what
``fastloop.calibration`` names (docs/CALIBRATION.md).
"""

from __future__ import annotations

import json
import sys
import time

from services.cli_serve import _add_client_options

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="poke the mirrors' modes and write the measured interaction model (fastloop.calibration)",
        description="Measure the slopes the WFS sees per unit command of each woofer actuator, the tweeter's "
        "kernel and the tip/tilt planes (Hadamard-coded push-pull pokes with the loop open, docs/CALIBRATION.md) "
        "and write the interaction-model file that `fastloop.calibration` loads for the POL slopes.",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="interaction-model file to write (.npz)")
    p.add_argument("--offline", action="store_true",
                   help="run the poke plan against the bench twin in this process instead of the running system")
    p.add_argument("--code-spread", type=int, default=None, metavar="K",
                   help="override calibration.code_spread (plan length and accuracy)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    _add_client_options(p)
    p.set_defaults(handler=_cmd_calibrate)


_shown = [0.0]


def _progress(done: int, total: int) -> None:
    """One progress line on stderr, rewritten at most twice a second (and at the end)."""
    now = time.monotonic()
    if done < total and now - _shown[0] < 0.5:
        return
    _shown[0] = now
    print(f"\rpfc calibrate: {done}/{total} frames ({100.0 * done / max(total, 1):.0f} %)", end="",
          file=sys.stderr, flush=True)


def _with_spread(cfg, spread):
    if spread is None:
        return cfg
    from services.config import PfcConfig

    data = cfg.model_dump()
    data["calibration"] = {**data["calibration"], "code_spread": int(spread)}
    return PfcConfig.model_validate(data)


def _cmd_calibrate(args) -> int:
    from pfc_core.calibration import CalibrationError
    from services.calibration_file import save_interaction_model
    from services.cli_serve import client_config
    from services.wire import WireError

    cfg = _with_spread(client_config(args), args.code_spread)
    try:
        if args.offline:
            from services.offline.calibrate import calibrate_offline

            model, info = calibrate_offline(cfg, progress=_progress)
        else:
            model, info = _calibrate_online(args, cfg)
        print(file=sys.stderr)
        path = save_interaction_model(args.out, model)
    except (CalibrationError, _CalibrateFailed, WireError) as exc:
        print(f"\npfc calibrate: {exc}", file=sys.stderr)
        return 1
    summary = {"file": str(path), "n": model.n, "n_act": model.n_act, "delay_frames": model.delay_frames,
               "fingerprint": model.fingerprint, "frames": info["frames"], "seconds": round(info["seconds"], 3),
               "noise": model.noise, "tip_tilt": model.tip_tilt_slopes is not None, "source": model.source}
    if args.json:
        json.dump(summary, sys.stdout, indent=2, default=float)
        print()
    else:
        nz = model.noise
        print(f"wrote {path}: N = {model.n}, {model.n_act} woofer actuators, delay {model.delay_frames}, "
              f"{info['frames']} frames in {info['seconds']:.1f} s; fingerprint {model.fingerprint}")
        parts = [f"{m} {100 * nz[f'{m}_relative']:.2f} %" for m in ("woofer", "tweeter_kernel", "tip_tilt")
                 if f"{m}_relative" in nz]
        if parts:
            print("  estimated relative RMS error of the responses: " + ", ".join(parts))
    return 0


class _CalibrateFailed(RuntimeError):
    """The running system did not calibrate (no loop, refused, timed out)."""


def _calibrate_online(args, cfg):
    """Start the plan on the fast loop, follow its progress, fetch and fit the responses."""
    from pfc_core.calibration import PokePlan, config_fingerprint, fit_interaction
    from services import wire
    from services.assembly import calibration_identity
    from services.cli_serve import _Client
    from services.transport import TransportError, query

    with _Client(args) as c:
        if not c.wait_for("fastloop"):
            raise _CalibrateFailed(f"no fast loop alive on {c.keys.alive('fastloop')} within {c.timeout} s "
                                   "(is the system up? `pfc calibrate --offline` runs against the bench twin)")
        key = c.keys.control("calibrate")

        def ask(action: str):
            req = wire.CalibrateRequest(action=action, code_spread=cfg.calibration.code_spread)
            try:
                replies = query(c.session, key, wire.encode_request(req), max(c.timeout, 5.0))
            except TransportError as exc:
                raise _CalibrateFailed(str(exc)) from None
            if not replies:
                raise _CalibrateFailed(f"no reply from {key} within {max(c.timeout, 5.0)} s (with authentication "
                                       "on, only an operator's requests reach the fast loop)")
            _, payload, ok = replies[0]
            if not ok:
                raise _CalibrateFailed(payload.decode(errors="replace"))
            return payload

        start = wire.decode_reply(ask("start"))
        if not start.applied:
            raise _CalibrateFailed(f"refused by the fast loop: {start.reason}")
        t0 = time.monotonic()
        deadline = t0 + cfg.calibration.timeout_s
        while True:
            res = wire.decode_calibration(ask("result"))
            if res.state == "done":
                break
            if res.state in ("failed", "idle"):
                raise _CalibrateFailed(f"the fast loop's calibration {res.state}: {res.reason}")
            _progress(res.frames_done, res.frames_total)
            if time.monotonic() > deadline:
                try:
                    ask("cancel")
                finally:
                    raise _CalibrateFailed(f"not finished after {cfg.calibration.timeout_s:g} s "
                                           f"({res.frames_done}/{res.frames_total} frames; are frames arriving?); "
                                           "cancelled, the loop's state is restored (calibration.timeout_s)")
            time.sleep(0.25)
    _progress(res.frames_total, res.frames_total)
    plan = PokePlan(**res.plan)
    identity = calibration_identity(cfg, tip_tilt_mirror=res.tip_tilt)
    model = fit_interaction(plan, res.responses, res.aperture, tip_tilt=res.tip_tilt, spare_responses=res.spares,
                            fingerprint=config_fingerprint(identity), identity=identity,
                            source=f"pfc calibrate (loop {cfg.zenoh.loop}, frames {res.first_frame}..)")
    return model, {"frames": res.frames_total, "seconds": time.monotonic() - t0}
