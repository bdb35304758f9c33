"""``pfc record``: ask the running recorder (``pfc serve recorder``) for a recording and follow it.

A client of :mod:`services.recorder_service`: it sends a :class:`services.wire.RecordRequest` to the
queryable ``control/record``, then follows the job on ``status/recorder`` until the file is closed
and prints a summary. Heavy imports (zenoh, the transport) stay inside the handlers so that
``pfc --help`` is fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

__all__ = ["register", "request_recording", "add_format_arguments", "PRECISION_CHOICES", "COMPRESSION_CHOICES"]

#: ``--precision`` / ``--compression`` values (override the recorder's ``recorder`` config section)
PRECISION_CHOICES = ("single", "double")
COMPRESSION_CHOICES = ("none", "lzf", "gzip")

#: the service whose ``control/record`` and ``status/<name>`` the client talks to
RECORDER = "recorder"


def add_format_arguments(p: argparse.ArgumentParser) -> None:
    """``--precision`` and ``--compression`` of a recording request (default: the recorder's own)."""
    p.add_argument("--precision", choices=list(PRECISION_CHOICES), default=None,
                   help="float32/complex64 or float64/complex128 arrays (default: the recorder's)")
    p.add_argument("--compression", choices=list(COMPRESSION_CHOICES), default=None,
                   help="HDF5 chunk compression (default: the recorder's)")


def request_recording(
    *, config_path: str | None, path: str, frames: int, streams: list[str] | None = None,
    timeout_s: float = 120.0, out=None, precision: str | None = None, compression: str | None = None,
) -> int:
    """`pfc record`: ask the running recorder for a recording and wait until the file is closed.

    Returns 0 when the recording completed, 1 when it was refused or failed,
    3 when no recorder answered.
    """
    from services import transport, wire
    from services.config import load_config

    out = sys.stdout if out is None else out
    cfg = load_config(config_path)
    keys = wire.Keys(cfg.zenoh.loop)
    req = wire.RecordRequest(path=str(path), frames=int(frames), streams=streams, precision=precision,
                             compression=compression)
    target = str(Path(path).expanduser().resolve()) if not os.path.isabs(path) else path
    with transport.open_session(cfg.zenoh, "record", hub=False) as session:
        if cfg.zenoh.auth == "on":
            try:  # a refused link is silent in Zenoh: name it instead of "no recorder answered"
                transport.require_link(session, cfg.zenoh, min(timeout_s, 10.0))
            except transport.TransportError as exc:
                print(f"pfc record: {exc}", file=sys.stderr)
                return 3
        replies = []
        deadline = time.monotonic() + min(timeout_s, 10.0)
        while not replies and time.monotonic() < deadline:
            replies = transport.query(session, keys.control("record"), wire.encode_request(req), timeout_s=2.0)
        if not replies:
            print(f"pfc record: no recorder answered on {keys.control('record')} (is one running? with "
                  "authentication on, only an operator's requests reach it)", file=sys.stderr)
            return 3
        _, payload, ok = replies[0]
        reply = wire.decode_reply(payload) if ok else None
        if reply is None or not reply.applied:
            why = reply.reason if reply is not None else payload.decode(errors="replace")
            print(f"pfc record: refused: {why}", file=sys.stderr)
            return 1
        print(reply.reason, file=out, flush=True)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = transport.get_status(session, keys, RECORDER, timeout_s=2.0).get(RECORDER, {})
            cur, last = st.get("recording") or {}, st.get("last_recording") or {}
            if cur and cur.get("path") == target:
                print(f"\r  frame {cur.get('last_frame')} rows {cur.get('rows', {}).get(cur['streams'][0], 0) if cur.get('streams') else 0}"
                      f"/{frames}", end="", file=out, flush=True)
            elif last and last.get("path") == target:
                print("", file=out)
                if last.get("state") != "done":
                    print(f"pfc record: recording failed: {last.get('error')}", file=sys.stderr)
                    return 1
                print(
                    f"recorded frames {last['start_frame']}..{last['end_frame']} into {last['path']}: "
                    f"rows {last['rows']}, dropped {last['dropped']} in gaps {last.get('gaps', {})}, "
                    f"rejected {last.get('rejected', {})}, coefficient sets {last['coefficient_versions']}",
                    file=out,
                )
                return 0
            time.sleep(0.2)
    print(f"\npfc record: timed out after {timeout_s} s", file=sys.stderr)
    return 1


def _cmd_record(args: argparse.Namespace) -> int:
    import tempfile

    from services.cli_serve import client_config
    from services.config import dump_config_toml

    cfg = client_config(args)
    with tempfile.TemporaryDirectory(prefix="pfc-record-") as tmp:
        # the client reads a file: this one carries --connect / --loop / PFC_* as well
        path = Path(tmp) / "client.toml"
        path.write_text(dump_config_toml(cfg))
        return request_recording(
            config_path=str(path),
            path=args.file,
            frames=args.frames,
            streams=args.streams,
            timeout_s=args.timeout,
            precision=args.precision,
            compression=args.compression,
        )


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``record`` to the ``pfc`` dispatcher."""
    from services.cli_serve import add_endpoint_options

    p = sub.add_parser(
        "record",
        help="ask the running recorder to record N frames into FILE",
        description="Ask the recorder service (over Zenoh) to record N frames into an HDF5 file and wait.",
    )
    p.add_argument("file", metavar="FILE", help="HDF5 file to write (path as seen by the recorder)")
    p.add_argument("--frames", type=int, required=True, metavar="N", help="number of frames to record")
    p.add_argument("--config", default=None, help="scenario TOML giving the Zenoh endpoints and loop name")
    add_endpoint_options(p)
    p.add_argument("--streams", nargs="+", default=None, metavar="STREAM", help="telemetry streams (default: config's recorder.streams)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S", help="give up after S seconds")
    add_format_arguments(p)
    p.set_defaults(handler=_cmd_record)
