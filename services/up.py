"""`pfc up`: the whole system on one machine, with a live status line and a summary.

The bench, the fast loop and the wind ID (plus the recorder with
``--record``) run as separate OS processes — ``python -m services.cli serve
TARGET`` with this interpreter, so nothing is forked with a live Zenoh
session — connected by an embedded Zenoh peer network on loopback: the
process named ``cfg.zenoh.hub`` (the bench by default, or ``up`` itself)
listens on ``cfg.zenoh.hub_listen``, the others connect to it. No router and
no containers.

Every run is its own system (:func:`own_network`): a free hub port and the
loop name ``up-<pid>`` unless the user fixes them (``--port``/``--loop`` or
the config's ``[zenoh]``; a fixed port in use stops the run before anything
starts). The services run with that configuration, written with their logs
into the log directory, which is kept after every exit and named in the
summary. With ``zenoh.auth = "on"`` (the default) the run also gets its own
credentials set in ``<logs>/credentials/`` (services/security.py): the
services run as their own identities from it, and the client line names the
operator's and the observer's files. Counters come only from the status replies of the processes this run
launched (by pid), and residual frames out of sequence are set aside; either
is reported as FOREIGN. Kernels missing from numba's cache are compiled once
here, with progress, before the services start (:mod:`services.kernel_cache`).

This process is a supervisor and an observer, never on the fast path: it
reads ``telemetry/residual`` (RMS per frame, controller and coefficient
version in force), ``telemetry/windid`` (what the wind ID found),
``control/coefficients/ack`` (swaps applied) and the services' liveliness
tokens and status queryables, and prints one status line. Each child is its
own process group (so a child's helpers, e.g. the wind ID's worker, go with
it) and is stopped by pid — SIGTERM, then SIGKILL after a grace period — on
normal exit, SIGINT and SIGTERM. A child that exits on its own is reported
with the tail of its log; losing the bench or the fast loop ends the run.

The default run tells the paper's story: the integrator starts, the wind ID
identifies the frozen flow from the POL telemetry and publishes a PFC
coefficient set (with ``windid.judge``, as configs/paper.toml has it, the best
of integrator, PFC and the slope predictor on a replay of recent telemetry),
the fast loop hot-swaps it in, and the summary compares the RMS residual
before and after.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from services.rms_history import RmsHistory

__all__ = ["run_up", "Child", "UpSummary", "launch_children", "stop_children", "own_network", "PortInUse"]

#: services launched, in start order
CORE_SERVICES = ("bench", "fastloop", "windid")
#: seconds a child gets to exit after SIGTERM before SIGKILL
GRACE_S = 8.0
#: frames skipped after the start and after a swap before averaging the RMS (loop settling)
SETTLE_FRAMES = 200
#: slow services `pfc up` restarts when they die (the bench or the fast loop dying ends the run)
RESTARTABLE = ("windid", "recorder")
#: restarts per slow service before it is given up, and the first wait (doubled each time)
MAX_RESTARTS = 5
RESTART_BACKOFF_S = 1.0
#: services started niced: nothing on the frame path waits for them, and at nice 0 their start-up
#: (imports, a worker process: ~0.8 s of CPU for the wind ID) took the two cores from the bench and
#: the fast loop while those got ready for frame 0. Niced, they still start at once on a busy machine
#: (started only once the loop ran instead, a wind ID on a loaded machine was up too late to identify
#: in a 20 s run). Each sets its own scheduling class when it runs (services/scheduling.py).
NICED_SERVICES = ("windid", "view")
NICE_AT_START = 10


@dataclass
class Child:
    """One launched service process."""

    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    exit_code: int | None = None
    crashed: bool = False
    restarts: int = 0
    restart_at: float | None = None  # monotonic time of the next restart, while one is due

    @property
    def pid(self) -> int:
        return -1 if self.proc is None else self.proc.pid

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def _service_argv(name: str, config_path: str, record_path: str | None, view_args: list[str] | None = None) -> list[str]:
    if name == "view":  # the dashboard: a client at idle priority (services/cli_view.py), not a service
        return [sys.executable, "-m", "services.cli", "view", "--config", config_path, *(view_args or [])]
    argv = [sys.executable, "-m", "services.cli", "serve", name, "--config", config_path]
    if name == "recorder" and record_path:
        argv += ["--output", str(Path(record_path).resolve())]
    if name == "bench" and record_path:
        # frame 0 only once the recorder listens: it must see the first coefficient set put,
        # which the wind ID may send before a slow recorder is up
        argv += ["--wait-for", "fastloop,recorder"]
    return argv


def _spawn(c: Child, mode: str = "wb") -> None:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.setdefault("MPLBACKEND", "Agg")
    log = open(c.log_path, mode)
    try:
        c.proc = subprocess.Popen(
            c.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env=env,
        )
    finally:
        log.close()  # the child holds its own descriptor
    if c.name in NICED_SERVICES:
        try:
            # from the parent, not a preexec_fn (unsafe once this process runs Zenoh's threads)
            os.setpriority(os.PRIO_PROCESS, c.proc.pid, NICE_AT_START)
        except OSError:
            pass


def launch_children(
    names, config_path: str, log_dir: Path, record_path: str | None = None, view_args: list[str] | None = None
) -> list[Child]:
    """Start each service as its own process group; stdout+stderr go to ``log_dir/<name>.log``."""
    children = []
    for name in names:
        c = Child(name, _service_argv(name, config_path, record_path, view_args), log_dir / f"{name}.log")
        _spawn(c)
        children.append(c)
    return children


def restart_recording_path(first: Path, restart: int) -> Path:
    """The file the recorder writes after its ``restart``-th restart: ``run.h5`` -> ``run.restart1.h5``."""
    return first.with_name(f"{first.stem}.restart{restart}{first.suffix}")


def first_recording_path(path: Path) -> Path:
    """The first file of a recording from any of its files: ``run.restart2.h5`` -> ``run.h5``."""
    return path.with_name(path.name.split(".restart")[0] + path.suffix) if ".restart" in path.name else path


def restart_child(c: Child) -> None:
    """Start a dead slow service again (its log continues; a recorder writes a new file beside the first)."""
    c.restarts += 1
    c.restart_at = None
    c.exit_code = None
    if c.name == "recorder" and "--output" in c.argv:
        i = c.argv.index("--output") + 1
        c.argv[i] = str(restart_recording_path(first_recording_path(Path(c.argv[i])), c.restarts))
    with open(c.log_path, "ab") as log:
        log.write(f"\n--- pfc up: restart {c.restarts} of {c.name} ---\n".encode())
    _spawn(c, "ab")


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)  # the child leads its own group (start_new_session)
    except (ProcessLookupError, PermissionError):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def stop_children(children: list[Child], grace_s: float = GRACE_S) -> None:
    """SIGTERM every live child (consumers first, the bench last), then SIGKILL stragglers, by pid."""
    order = sorted(children, key=lambda c: {"windid": 0, "recorder": 1, "fastloop": 2, "bench": 3}.get(c.name, 0))
    for c in order:
        if c.proc is not None and c.proc.poll() is None:
            _signal_group(c.proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in order:
        if c.proc is None:
            continue
        try:
            c.proc.wait(timeout=max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(c.proc.pid, signal.SIGKILL)
            c.proc.wait(timeout=5.0)
        # helpers left in the child's group (e.g. the wind ID's worker) go too
        _signal_group(c.proc.pid, signal.SIGKILL)
        if c.exit_code is None:
            c.exit_code = c.proc.returncode


# --------------------------------------------------------------------------- own network
class PortInUse(ValueError):
    """The hub endpoint the user asked for is taken (another system listens there)."""


_TCP = re.compile(r"^tcp/(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d+)$")


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _port_taken(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # SO_REUSEADDR: a port in TIME_WAIT after a finished run is free; a listening one is not
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def own_network(cfg, port: int | None = None, loop: str | None = None, services: tuple[str, ...] = CORE_SERVICES):
    """The configuration of one `pfc up` system: its own hub port and loop name.

    Two systems on one machine mix when they share a hub endpoint and a loop
    name (the second one's services join the first one's network and publish
    under the same keys). So, in peer mode:

    * the loop name is ``loop``, else the config's ``zenoh.loop`` if the file
      sets it, else ``up-<pid>`` (unique on the machine);
    * the hub port is ``port``, else the config's ``zenoh.hub_listen`` port if
      the file sets it, else a free port; a fixed port that is taken raises
      :class:`PortInUse` before anything starts. Every process connects to the
      hub endpoint;
    * the telemetry publisher and each of ``services`` but the hub listen on a
      free port of the same host each (unless the file's ``zenoh.service_listen``
      names the process), which the processes that need them dial.

    Client mode (a router topology) keeps its endpoints; only the loop name applies.

    Returns
    -------
    (PfcConfig, str)
        The configuration to give the services, and the hub endpoint clients connect to.
    """
    from services.config import PfcConfig
    from services.transport import TELEMETRY_SESSION

    z = cfg.zenoh
    if loop is None:
        loop = z.loop if "loop" in z.model_fields_set else f"up-{os.getpid()}"
    update: dict = {"loop": loop}
    if z.mode == "client":
        endpoint = z.connect[0] if z.connect else ""
    else:
        base = z.hub_listen[0] if z.hub_listen else "tcp/127.0.0.1:0"
        m = _TCP.match(base)
        if m is None:
            raise ValueError(f"zenoh.hub_listen: pfc up needs a tcp/HOST:PORT endpoint, got {base!r}")
        host = m["host"].strip("[]")
        fixed = port if port else (int(m["port"]) if "hub_listen" in z.model_fields_set else 0)
        if fixed:
            if _port_taken(host, fixed):
                raise PortInUse(
                    f"port {fixed} on {host} is already in use (another `pfc up` or Zenoh process?); "
                    "nothing was started. Run without --port (and without zenoh.hub_listen in the config) "
                    "to take a free port, or pick another one."
                )
            chosen = fixed
        else:
            chosen = _free_port(host)
        endpoint = f"tcp/{m['host']}:{chosen}"
        update.update(hub_listen=[endpoint], connect=[endpoint])
        # the telemetry publisher and each service but the hub on a port of its own, dialled by
        # the processes that need it instead of left to gossip (services/transport.py)
        service_listen = dict(z.service_listen)
        taken = {chosen} | {int(e_m["port"]) for eps in service_listen.values() for e in eps
                            if (e_m := _TCP.match(e)) is not None}
        for name in (TELEMETRY_SESSION, *services):
            if name == z.hub or name in service_listen:
                continue
            free = _free_port(host)
            while free in taken:
                free = _free_port(host)
            taken.add(free)
            service_listen[name] = [f"tcp/{m['host']}:{free}"]
        update["service_listen"] = service_listen
    data = cfg.model_dump()
    data["zenoh"] = {**z.model_dump(), **update}
    return PfcConfig.model_validate(data), endpoint


# --------------------------------------------------------------------------- observation
def _signed(v: float, decimals: int = 3) -> str:
    """``+0.250`` / ``-0.125``; a value that rounds to zero prints ``+0.000``, never ``-0.000``."""
    r = round(float(v), decimals)
    return f"{(r if r != 0 else 0.0):+.{decimals}f}"


@dataclass
class UpSummary:
    """What `pfc up` learnt during the run (plain values, printed at the end)."""

    duration_s: float = 0.0
    frames: int = 0
    frame_rate_hz: float = 0.0
    rms_before_nm: float | None = None
    rms_after_nm: float | None = None
    swap_frame: int | None = None
    swaps_applied: int = 0
    swaps_rejected: int = 0
    wind: list[dict] = field(default_factory=list)
    wind_message: str = ""
    frames_lost: int = 0
    bench_counts: dict = field(default_factory=dict)
    latency_us_p50: float | None = None
    latency_us_p99: float | None = None
    controller: str = ""
    version: int = -1
    crashed: list[str] = field(default_factory=list)
    #: slow services restarted after they died: "name (exit N), restart k"
    restarted: list[str] = field(default_factory=list)
    record_path: str | None = None
    #: what came from another system on this loop's keys and was not counted
    foreign: list[str] = field(default_factory=list)
    #: service -> its status's "refused" map (what Zenoh refused it: links, ACL-dropped messages)
    refused: dict = field(default_factory=dict)
    #: service -> what it counts ("links", "all", "off"), from its status
    refusals_mode: dict = field(default_factory=dict)
    log_dir: str | None = None
    #: what each file of the recording holds and lacks (read after the recorder stopped), or why
    #: it cannot be read
    recordings: list = field(default_factory=list)
    #: the recorder's last failure, from its status at the end of the run ("" if none)
    recorder_error: str = ""
    #: telemetry records the fast loop's publisher dropped (sent to no one, recorded nowhere)
    telemetry_dropped: int = 0

    def lines(self) -> list[str]:
        def nm(v):
            return "n/a" if v is None else f"{v:.1f} nm"

        out = [f"pfc up: {self.frames} frames in {self.duration_s:.1f} s ({self.frame_rate_hz:.0f} frames/s)"]
        ratio = ""
        if self.rms_before_nm and self.rms_after_nm:
            ratio = f"  (x{self.rms_before_nm / self.rms_after_nm:.2f} lower)"
        out.append(
            f"  RMS residual (median per frame) before swap: {nm(self.rms_before_nm)}, after: {nm(self.rms_after_nm)}{ratio}"
        )
        if self.wind:
            ws = "; ".join(
                f"v = ({_signed(w['vx'])}, {_signed(w['vy'])}) subap/frame, metric {w['metric']:.2f}" for w in self.wind
            )
            out.append(f"  identified wind: {ws}")
        else:
            out.append(f"  identified wind: none ({self.wind_message or 'no identification finished'})")
        sw = f"  swaps applied: {self.swaps_applied}"
        if self.swap_frame is not None:
            sw += f" (first at frame {self.swap_frame})"
        if self.swaps_rejected:
            sw += f", rejected: {self.swaps_rejected}"
        out.append(sw + f"; now {self.controller or '?'} v{self.version}")
        lost = f"  frames lost: {self.frames_lost}"
        published = sum(int(self.bench_counts.get(k) or 0) for k in ("in_time", "late", "missing"))
        if self.frames_lost and published:
            lost += f" ({100.0 * self.frames_lost / published:.2f} % of the {published} the bench published)"
        if self.bench_counts:
            lost += " (bench: " + ", ".join(f"{k} {v}" for k, v in self.bench_counts.items()) + ")"
        out.append(lost)
        if self.latency_us_p50 is not None:
            out.append(f"  slopes -> commands at the bench: p50 {self.latency_us_p50:.0f} us, p99 {self.latency_us_p99:.0f} us")
        if self.telemetry_dropped:
            out.append(f"  TELEMETRY DROPPED: {self.telemetry_dropped} records the fast loop's publisher could not "
                       "send (no subscriber got them; the recording has them as gaps)")
        if self.record_path:
            out.extend(self.recording_lines())
        if any(m != "off" for m in self.refusals_mode.values()):  # auth off: nothing is refused
            out.append("  refused by Zenoh (links, access control): " + self.refused_line())
        if self.foreign:
            out.append(f"  FOREIGN (another system on this loop, not counted): {'; '.join(self.foreign)}")
        if self.restarted:
            out.append(f"  RESTARTED: {'; '.join(self.restarted)}")
        if self.crashed:
            out.append(f"  CRASHED: {', '.join(self.crashed)}")
        if self.log_dir:
            out.append(f"  service logs: {self.log_dir}")
        return out

    def recording_lines(self) -> list[str]:
        """The recording's state, rows and gaps per file; failures and gaps in capitals."""
        if not self.recordings:
            return [f"  recording: {self.record_path}"]
        out = []
        for r in self.recordings:
            if isinstance(r, str):
                out.append(f"  RECORDING FAILED: {r}" + (f"; the recorder said: {self.recorder_error}"
                                                         if self.recorder_error else ""))
                continue
            main = sorted(k for k in r.rows if "." not in k and k != "coefficient_version")  # not the companions
            rows = ", ".join(f"{k} {r.rows[k]}" for k in main) or "none"
            missing = [k for k in main if r.frames_missing.get(k)]
            if r.state == "failed":
                out.append(f"  RECORDING FAILED: {r.path}: {r.error or 'no reason given'} (rows: {rows})")
            elif r.state != "done":
                out.append(f"  RECORDING NOT CLOSED: {r.path} (state {r.state or 'none'!r}; readable up to its "
                           f"last flush; rows: {rows})")
            else:
                out.append(f"  recording: {r.path} (rows: {rows}" + ("" if missing else "; no frame missing") + ")")
            if missing:
                out.append("  RECORDING GAPS: frames missing from the file: "
                           + ", ".join(f"{k} {r.frames_missing[k]} in {r.gaps.get(k, 0)} gaps" for k in missing)
                           + (" (the frames the loop lost among them)" if self.frames_lost else ""))
        return out

    def refused_line(self) -> str:
        """``bench 0, fastloop 3 (acl:observer:Query:control/gain 3) ...``, what each service counts."""
        parts = []
        for name in sorted(self.refusals_mode):
            got = self.refused.get(name) or {}
            what = f" ({', '.join(f'{k} {v}' for k, v in sorted(got.items()))})" if got else ""
            parts.append(f"{name} {sum(got.values())}{what} [{self.refusals_mode[name]}]")
        return "; ".join(parts)


class _Observer:
    """The up process's own Zenoh session: telemetry and status of the running system."""

    def __init__(self, cfg, own_pids: dict[str, int] | None = None):
        from services import transport, wire

        self.wire = wire
        self.transport = transport
        self.keys = wire.Keys(cfg.zenoh.loop)
        # zenoh_config decides: if cfg.zenoh.hub == "up" this session is the hub and listens
        self.session = transport.open_session(cfg.zenoh, "up", scouting_delay_ms=transport.SERVICE_SCOUTING_DELAY_MS)
        self.is_hub = cfg.zenoh.mode == "peer" and cfg.zenoh.hub == "up"
        self.sub_res = transport.ring_subscriber(self.session, self.keys.telemetry("residual"), capacity=4096)
        self.sub_wind = transport.ring_subscriber(self.session, self.keys.telemetry("windid"), capacity=16)
        self.sub_ack = transport.ring_subscriber(self.session, self.keys.coefficients_ack, capacity=64)
        self.rms = RmsHistory()  # per-frame RMS (nm), subsampled to a fixed size for the summary's medians
        self.last_frame = -1
        self.controller = ""
        self.version = -1
        self.wind: list[dict] = []
        self.wind_message = ""
        self.acks_applied: list[dict] = []
        self.acks_rejected = 0
        self.swap_frames: list[int] = []
        self._last_kind = None
        #: service name -> pid of the process this run launched; status from any other pid is foreign
        self.own_pids: dict[str, int] = dict(own_pids or {})
        self.foreign_status: dict[str, set[int]] = {}
        self.foreign_frames = 0

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closing at exit must not raise
            pass

    def drain(self) -> None:
        wire = self.wire
        while (s := self.sub_res.try_recv()) is not None:
            try:
                m = wire.decode_telemetry(s.payload, "residual")
            except wire.WireError:
                continue
            if m.frame <= self.last_frame:
                # one fast loop publishes its frames in increasing order: a repeated or earlier
                # frame is another fast loop publishing under the same keys
                self.foreign_frames += 1
                continue
            rms = m.fields.get("rms_nm")
            if isinstance(rms, (int, float)):
                self.rms.append(m.frame, float(rms))
            if self._last_kind is not None and (m.controller, m.version) != self._last_kind:
                self.swap_frames.append(m.frame)
            self._last_kind = (m.controller, m.version)
            self.last_frame = max(self.last_frame, m.frame)
            self.controller, self.version = m.controller, m.version
        while (s := self.sub_wind.try_recv()) is not None:
            try:
                m = wire.decode_telemetry(s.payload, "windid")
            except wire.WireError:
                continue
            layers = m.fields.get("layers") or []
            if layers:
                self.wind = [dict(L) for L in layers]
            self.wind_message = str(m.fields.get("message", ""))
        while (s := self.sub_ack.try_recv()) is not None:
            try:
                r = wire.decode_reply(s.payload)
            except wire.WireError:
                continue
            if r.applied:
                self.acks_applied.append(r.model_dump())
            else:
                self.acks_rejected += 1

    def alive(self) -> set[str]:
        try:
            return self.transport.alive_services(self.session, self.keys, timeout_s=0.3)
        except Exception:  # noqa: BLE001
            return set()

    def status(self, service: str) -> dict:
        """The status map of *our* ``service``: replies from a process this run did not launch are
        set aside (and reported), so counters never mix two systems."""
        try:
            replies = self.transport.query(self.session, self.keys.status(service), None, timeout_s=0.5)
        except Exception:  # noqa: BLE001
            return {}
        own = self.own_pids.get(service)
        for _key, payload, ok in replies:
            if not ok:
                continue
            try:
                st = self.wire.decode_status(payload)
            except self.wire.WireError:
                continue
            pid = st.get("pid")
            if own is None or pid == own:
                return st
            self.foreign_status.setdefault(service, set()).add(int(pid) if isinstance(pid, int) else -1)
        return {}

    def foreign(self) -> list[str]:
        out = [f"{n} status from pid {', '.join(str(p) for p in sorted(ps))}"
               for n, ps in sorted(self.foreign_status.items())]
        if self.foreign_frames:
            out.append(f"{self.foreign_frames} residual frames out of sequence")
        return out

    def rms_window(self, lo: int, hi: int | None = None) -> float | None:
        """Median of the per-frame RMS residual over frames ``[lo, hi)`` (of the frames kept:
        services.rms_history subsamples a long run evenly, in fixed memory).

        The median, not the mean square: a phase plate's reset sends a spike
        through the loop every plate length, and a handful of those frames
        would otherwise decide the comparison.
        """
        return self.rms.median(lo, hi)


def _status_line(obs: _Observer, bench: dict, fast: dict, alive: set[str], names, t: float) -> str:
    rms = obs.rms.last_rms_nm
    lat = bench.get("latency_us_p50")
    svc = " ".join(f"{n}{'+' if n in alive else '-'}" for n in names)
    if obs.last_frame < 0:
        waiting = [n for n in names if n not in alive]
        what = f"waiting for {', '.join(waiting)}" if waiting else "waiting for frame 0"
        return f"t={t:5.1f}s | starting: {what} | {svc}"
    parts = [
        f"t={t:5.1f}s",
        f"frame {max(obs.last_frame, int(bench.get('frame') or -1))}",
        f"{bench.get('frame_rate_hz') or 0:6.0f} fps",
        f"lat {lat:.0f}us" if isinstance(lat, (int, float)) else "lat -",
        f"RMS {rms:6.1f} nm" if rms is not None else "RMS -",
        f"{obs.controller or fast.get('controller', '?')} v{obs.version}",
        f"swaps {len(obs.acks_applied)}",
        svc,
    ]
    return " | ".join(parts)


# --------------------------------------------------------------------------- main entry
def run_up(
    config_path: str,
    duration_s: float = 30.0,
    record_path: str | None = None,
    *,
    quiet: bool = False,
    status_interval_s: float = 0.5,
    log_dir: str | Path | None = None,
    port: int | None = None,
    loop: str | None = None,
    out=None,
    view_args: list[str] | None = None,
) -> int:
    """Launch the system, watch it, stop it, print the summary.

    ``port`` / ``loop``: the hub port and loop name of this system (default: a
    free port and ``up-<pid>``, see :func:`own_network`). ``log_dir``: where
    the services' logs and the configuration they ran with go (default: a new
    directory under the temporary directory); it is kept after every exit.

    ``view_args`` (a list, possibly empty) also starts the dashboard, ``pfc view`` with those options.

    Returns 0 on a clean run, 1 if a child crashed or the loop never ran.
    """
    from services.config import dump_config_toml, load_config
    from services.kernel_cache import layer_counts, precompile
    from services.security import secure_endpoint

    out = sys.stdout if out is None else out
    cfg = load_config(config_path)  # fails here, with the field named, before anything starts
    names = list(CORE_SERVICES) + (["recorder"] if record_path else []) + (["view"] if view_args is not None else [])
    # the dashboard is a client of the services, nobody dials it
    cfg, endpoint = own_network(cfg, port=port, loop=loop,
                                services=tuple(n for n in names if n != "view"))  # a taken port fails here too
    loop_name = cfg.zenoh.loop
    if record_path:
        parent = Path(record_path).resolve().parent
        if not parent.is_dir():
            raise FileNotFoundError(f"--record: directory {parent} does not exist")
        if Path(record_path).is_dir():
            raise FileNotFoundError(f"--record: {Path(record_path).resolve()} is a directory, not a file name")
    if log_dir is None:
        log_dir = tempfile.mkdtemp(prefix=f"pfc-up-{loop_name}-")
    log_dir = Path(log_dir).resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    creds_dir = None
    if cfg.zenoh.auth == "on":
        # a fresh credentials set per system: only processes given these files can join it
        from services.config import PfcConfig
        from services.security import write_credentials

        creds_dir = write_credentials(log_dir / "credentials", overwrite=True)
        endpoint = secure_endpoint(endpoint)  # every link of the system is TLS
        data = cfg.model_dump()
        data["zenoh"]["credentials_dir"] = str(creds_dir)
        cfg = PfcConfig.model_validate(data)
    # the services run with exactly this file: this system's port, loop name and credentials
    run_config = log_dir / "config.toml"
    run_config.write_text(
        f"# pfc up: {Path(config_path).resolve()} with this system's own Zenoh endpoint and loop name\n"
        + dump_config_toml(cfg)
    )

    stop = threading.Event()
    got_signal: list[int] = []

    def _on_signal(signum, _frame):  # noqa: ARG001
        got_signal.append(signum)
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)

    summary = UpSummary(record_path=str(Path(record_path).resolve()) if record_path else None, log_dir=str(log_dir))
    children: list[Child] = []
    obs: _Observer | None = None
    tty = hasattr(out, "isatty") and out.isatty()
    t_start = time.monotonic()
    try:
        # once here, with progress, instead of three services compiling the same kernels at once
        precompile(layer_counts(cfg), out=out, prefix="pfc up")
        if cfg.zenoh.mode == "peer" and cfg.zenoh.hub == "up":
            obs = _Observer(cfg)  # the hub first, so the services find it at once
        children = launch_children(names, str(run_config), log_dir, record_path, view_args)
        if obs is None:
            obs = _Observer(cfg)
        obs.own_pids = {c.name: c.pid for c in children}
        t_launch = time.monotonic()  # the 60 s allowance for frame 0 starts after any compilation
        print(
            f"pfc up: {', '.join(f'{c.name}[{c.pid}]' for c in children)}; loop '{loop_name}', "
            f"hub {cfg.zenoh.hub} on {endpoint}; "
            + ("until interrupted" if duration_s <= 0 else f"{duration_s:g} s"),
            file=out, flush=True,
        )
        # clients dial the hub and every process with a port of its own, as the observer does
        dial = [endpoint] + [secure_endpoint(e) if creds_dir is not None else e
                             for eps in cfg.zenoh.service_listen.values() for e in eps]
        flags = " ".join(f"--connect {e}" for e in dial)
        if creds_dir is not None:
            print(
                f"pfc up: clients: {flags} --loop {loop_name} --credentials {creds_dir}/operator.json   "
                f"(or: export PFC_CONNECT={','.join(dial)} PFC_LOOP={loop_name} "
                f"PFC_CREDENTIALS={creds_dir}/operator.json); read-only: {creds_dir}/observer.json; "
                f"logs in {log_dir}",
                file=out, flush=True,
            )
        else:
            print(
                f"pfc up: clients: {flags} --loop {loop_name}   "
                f"(or: export PFC_CONNECT={','.join(dial)} PFC_LOOP={loop_name}); logs in {log_dir}; "
                "UNAUTHENTICATED (zenoh.auth = \"off\")",
                file=out, flush=True,
            )
        t_run = None  # set when frames start to flow
        next_status = 0.0
        bench_st: dict = {}
        fast_st: dict = {}
        last_print = -1e9
        while not stop.is_set():
            obs.drain()
            now = time.monotonic()
            for c in children:
                if c.restart_at is not None and now >= c.restart_at:
                    restart_child(c)
                    obs.own_pids[c.name] = c.pid
                    print(f"\npfc up: {c.name} restarted [pid {c.pid}] (restart {c.restarts} of {MAX_RESTARTS})",
                          file=out, flush=True)
                if c.exit_code is None and c.restart_at is None and c.proc.poll() is not None:
                    c.exit_code = c.proc.returncode
                    print(f"\npfc up: {c.name} [pid {c.pid}] exited with status {c.exit_code}; last log lines:\n"
                          + c.log_tail(), file=out, flush=True)
                    if c.name in RESTARTABLE and c.restarts < MAX_RESTARTS:
                        wait_s = RESTART_BACKOFF_S * 2 ** c.restarts
                        c.restart_at = now + wait_s
                        summary.restarted.append(f"{c.name} (exit {c.exit_code}), restart {c.restarts + 1}")
                        print(f"pfc up: restarting {c.name} in {wait_s:g} s", file=out, flush=True)
                    else:
                        c.crashed = True
                        summary.crashed.append(f"{c.name} (exit {c.exit_code})"
                                               + (f" after {c.restarts} restarts" if c.restarts else ""))
            if any(c.crashed and c.name in ("bench", "fastloop") for c in children):
                break
            first = t_run is None and obs.last_frame >= 0
            if first:
                t_run = now
            if now >= next_status or first:
                next_status = now + status_interval_s
                bench_st = obs.status("bench") or bench_st
                fast_st = obs.status("fastloop") or fast_st
                if not quiet:
                    line = _status_line(obs, bench_st, fast_st, obs.alive(), names, now - t_start)
                    if tty:
                        print("\r" + line[:160].ljust(160), end="", file=out, flush=True)
                    elif first or now - last_print >= max(2.0, status_interval_s):
                        print(line, file=out, flush=True)
                        last_print = now
            if duration_s > 0 and t_run is not None and now - t_run >= duration_s:
                break
            if duration_s > 0 and t_run is None and now - t_launch > duration_s + 60.0:
                print("\npfc up: no telemetry from the fast loop within 60 s", file=out, flush=True)
                summary.crashed.append("no frames")
                break
            stop.wait(0.02)
        if tty and not quiet:
            print("", file=out)
        # last look before stopping: final counters
        obs.drain()
        bench_st = obs.status("bench") or bench_st
        fast_st = obs.status("fastloop") or fast_st
        _fill_summary(summary, obs, bench_st, fast_st, time.monotonic() - (t_run or t_start))
        for c in children:
            st = {"bench": bench_st, "fastloop": fast_st}.get(c.name) or (
                obs.status(c.name) if c.name in ("windid", "recorder") else {})
            if c.name == "recorder" and st.get("recording_last_error"):
                summary.recorder_error = str(st["recording_last_error"])
            if "refusals" in st:  # a service that reports what Zenoh refused it
                summary.refusals_mode[c.name] = str(st["refusals"])
                summary.refused[c.name] = {str(k): int(v) for k, v in (st.get("refused") or {}).items()}
    finally:
        stop_children(children)
        if obs is not None:
            obs.close()
        for sig, h in previous.items():
            signal.signal(sig, h)
    if record_path:
        summary.recordings = [_completeness(p) for p in _recording_files(children, record_path)]
    for c in children:
        # a child that had to be killed, or failed on the way out, is worth saying
        if not c.crashed and c.exit_code not in (0, -signal.SIGTERM, None):
            print(f"pfc up: {c.name} exited with status {c.exit_code} at shutdown", file=out)
    for line in summary.lines():
        print(line, file=out)
    out.flush()
    if got_signal and not summary.crashed:
        return 0
    return 1 if summary.crashed or summary.frames == 0 else 0


def _recording_files(children: list[Child], record_path: str) -> list[Path]:
    """The recording's files: the first and one per restart of the recorder (:func:`restart_child`)."""
    first = Path(record_path).resolve()
    restarts = max((c.restarts for c in children if c.name == "recorder"), default=0)
    return [first] + [restart_recording_path(first, k) for k in range(1, restarts + 1)]


def _completeness(path: Path):
    """:class:`~services.recording.RecordingCompleteness` of a file, or why it has none."""
    from services.recording import RecordingError, recording_completeness

    try:
        return recording_completeness(path)
    except RecordingError as exc:
        return f"no readable recording: {exc}"
    except Exception as exc:  # noqa: BLE001 - h5py's own errors: the run's summary still prints
        return f"{path}: unreadable: {type(exc).__name__}: {exc}"


def _fill_summary(s: UpSummary, obs: _Observer, bench: dict, fast: dict, run_s: float) -> None:
    s.duration_s = run_s
    s.frames = int(fast.get("frames") or (obs.last_frame + 1 if obs.last_frame >= 0 else 0))
    s.frame_rate_hz = s.frames / run_s if run_s > 0 else 0.0
    s.controller = fast.get("controller") or obs.controller
    s.version = int(fast.get("version", obs.version) if fast.get("version") is not None else obs.version)
    s.swaps_applied = len(obs.acks_applied)
    s.swaps_rejected = obs.acks_rejected
    s.foreign = obs.foreign()
    acks = obs.acks_applied
    log = fast.get("swaps")
    if isinstance(log, list) and int(fast.get("swaps_total") or 0) <= len(log):
        # our fast loop's own list of what it installed decides; an ack it did not send is foreign
        own = {(int(w.get("frame", -1)), int(w.get("version", -1))) for w in log if w.get("what") == "coefficients"}
        acks = [a for a in obs.acks_applied if (int(a.get("frame", -1)), int(a.get("version", -1))) in own]
        s.swaps_applied = len(own)
        if len(acks) < len(obs.acks_applied):
            s.foreign.append(f"{len(obs.acks_applied) - len(acks)} coefficient acks")
    s.wind = obs.wind
    s.wind_message = obs.wind_message
    counts = bench.get("counts") or {}
    s.bench_counts = {k: v for k, v in counts.items() if k in ("in_time", "late", "missing")}
    s.frames_lost = int(fast.get("frames_lost") or 0) + int(counts.get("missing") or 0)
    s.telemetry_dropped = int(fast.get("telemetry_dropped") or 0)
    s.latency_us_p50 = bench.get("latency_us_p50")
    s.latency_us_p99 = bench.get("latency_us_p99")
    first = obs.rms.first_frame or 0
    swap = None
    if acks:
        swap = min(int(a["frame"]) for a in acks if a.get("frame", -1) >= 0) if any(
            a.get("frame", -1) >= 0 for a in acks) else None
    if swap is None and obs.swap_frames:
        swap = obs.swap_frames[0]
    s.swap_frame = swap
    if swap is None:
        s.rms_before_nm = obs.rms_window(first + SETTLE_FRAMES)
        s.rms_after_nm = None
    else:
        before_lo = min(first + SETTLE_FRAMES, max(first, swap - SETTLE_FRAMES))
        s.rms_before_nm = obs.rms_window(before_lo, swap)
        s.rms_after_nm = obs.rms_window(swap + SETTLE_FRAMES)
