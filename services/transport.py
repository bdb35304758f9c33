"""Zenoh plumbing shared by every service and tool: sessions, QoS, channels, liveliness,
signals, logging, and a small :class:`Service` base.

Rules this module encodes (docs/ARCHITECTURE.md, "Processes and cores"; docs/PROTOCOL.md for QoS):

* Zenoh is never called from inside a subscriber or queryable callback. The
  fast path pulls from a ``RingChannel`` with ``try_recv``; everything else
  (control queries, coefficient puts, status) is drained by one control thread
  (:meth:`Service.add_queryable`, :meth:`Service.add_subscription`) that may
  call Zenoh freely because it is an ordinary thread, not a callback.
* Loop topics use ``Priority.REAL_TIME``, ``express=True`` and
  ``CongestionControl.DROP``: a slow receiver drops frames, it never stalls the
  sender. Telemetry is lower priority and also drops. Control traffic blocks
  (it is rare and must arrive).
* Sessions are always closed (``Service.close`` / context managers): a Python
  process holding an open session can hang at exit.
* Processes are started fresh (subprocess, or multiprocessing "spawn"); a
  session inherited through ``fork`` is dead.
"""

from __future__ import annotations

import _thread
import faulthandler
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from services import refusals, scheduling, wire
from services.config import PfcConfig, ZenohConfig

__all__ = [
    "QOS",
    "TransportError",
    "zenoh_config",
    "open_session",
    "require_link",
    "declare_publisher",
    "ring_subscriber",
    "declare_alive",
    "alive_services",
    "wait_for_alive",
    "install_stop_signals",
    "arm_shutdown_watchdog",
    "SHUTDOWN_BUDGET_S",
    "EXIT_SHUTDOWN_TIMEOUT",
    "FrameLogger",
    "get_logger",
    "query",
    "request",
    "get_status",
    "Service",
]


class TransportError(RuntimeError):
    """The Zenoh network cannot be reached or did not answer."""


# QoS per topic class. Keys are the names services use; values are the
# declare_publisher keyword arguments.
#: how long a link's opening (handshake, authentication) may take before Zenoh gives up (ms)
_LINK_ESTABLISH_MS = 30_000
#: session name of the fast loop's telemetry publisher (services/telemetry_publisher.py)
TELEMETRY_SESSION = "fastloop-telemetry"
#: how long a long-running process's session open waits for its links (Zenoh's default is 500 ms):
#: services wait for what they need explicitly (the bench for the fast loop's liveliness, subscribers
#: for the links that bring their data), and at start-up those 0.5 s came one after another (the
#: fast loop, then its telemetry publisher, before frame 0)
SERVICE_SCOUTING_DELAY_MS = 50
#: how a peer re-dials an endpoint that did not answer: first after 50 ms, then 1.5x, at most 1 s apart
_CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 1.5}

QOS: dict[str, dict[str, Any]] = {
    # slopes and DM commands: never batched, never block, highest priority
    "loop": dict(
        priority=zenoh.Priority.REAL_TIME,
        express=True,
        congestion_control=zenoh.CongestionControl.DROP,
    ),
    # telemetry to viewers, the wind ID, the recorder: dropped under congestion
    "telemetry": dict(
        priority=zenoh.Priority.DATA_LOW,
        express=False,
        congestion_control=zenoh.CongestionControl.DROP,
    ),
    # coefficient sets, acknowledgements, status: rare, must arrive
    "control": dict(
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
        congestion_control=zenoh.CongestionControl.BLOCK,
    ),
    # a stream whose every sample matters (e.g. towards a recorder that must not lose frames)
    "reliable": dict(
        priority=zenoh.Priority.DATA,
        express=False,
        congestion_control=zenoh.CongestionControl.BLOCK,
    ),
}


# --------------------------------------------------------------------------- sessions
def zenoh_config(
    zcfg: ZenohConfig, service: str, *, hub: bool | None = None, scouting_delay_ms: int | None = None
) -> zenoh.Config:
    """The ``zenoh.Config`` of one process.

    Parameters
    ----------
    zcfg : ZenohConfig
        ``cfg.zenoh``.
    service : str
        Name of the process (``bench``, ``fastloop``, ``cli``...). In peer mode
        the service named ``zcfg.hub`` listens on ``zcfg.hub_listen``.
    hub : bool, optional
        Force (or forbid) the hub role, e.g. for a launcher that is the hub itself.
    scouting_delay_ms : int, optional
        How long opening a peer session waits for its links before it returns
        (Zenoh's default: 500 ms). Services pass :data:`SERVICE_SCOUTING_DELAY_MS`.
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(zcfg.mode))
    is_hub = (service == zcfg.hub) if hub is None else hub
    if zcfg.mode == "client":
        listen: list[str] = []
        connect = list(zcfg.connect)
    elif is_hub and zcfg.hub_listen:
        listen = list(zcfg.hub_listen)
        # connecting to our own listen endpoint would only make a loop to ourselves
        connect = [e for e in zcfg.connect if e not in listen]
    else:
        # Peers listen on ephemeral ports: in Zenoh's peer-to-peer routing a
        # peer does not forward between two other peers, so the non-hub peers
        # must be able to reach each other directly (learnt through gossip).
        listen = list(zcfg.peer_listen)
        connect = list(zcfg.connect)
    if zcfg.mode == "peer" and zcfg.service_listen:
        # Links to processes with endpoints of their own are dialled, never left to gossip: a link
        # learnt by gossip is tried once, when the news of the other peer arrives, and on a loaded
        # machine that one try can fail for the whole run (seen: `pfc up` never reaching the bench,
        # telemetry that did not flow for ~10 s). A dialled endpoint is re-dialled until it answers.
        if service in zcfg.service_listen and not is_hub:
            listen = list(zcfg.service_listen[service])
        if not is_hub:
            # each pair once: a listed process dials those before it, any other process all of them
            for name, endpoints in zcfg.service_listen.items():
                if name == service:
                    break
                connect += [e for e in endpoints if e not in connect and e not in listen]
        # ... and only so: a peer that also dials what gossip names opens a second link to a peer
        # that is dialling it, which (with authentication on) that peer refuses, and Zenoh then
        # re-dials the configured endpoint every second for the whole run, a TLS handshake each
        # time on the frame path's cores (measured: late frames in a cluster every ~1.01 s)
        conf.insert_json5("scouting/gossip/autoconnect", json.dumps({"router": [], "peer": [], "client": []}))
    if zcfg.auth == "on":
        from services import security  # the credentials are read here, where a bad file is named

        if security.identity_for(service) is None or zcfg.credentials_dir is None:
            # a client (or a process without the system's dictionary) could admit nobody: it dials only
            listen = []
        entries, _ident = security.session_security(
            service, zcfg.credentials_dir, zcfg.credentials, listens=bool(listen))
        listen = [security.secure_endpoint(e) for e in listen]
        connect = [security.secure_endpoint(e) for e in connect]
        for path, value in entries.items():
            conf.insert_json5(path, json.dumps(value))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(zcfg.multicast_scouting)))
    # Zenoh's shared memory (on by default for large messages between local peers) gave no
    # latency gain here, and a starved subscriber (the recorder, with the loop at real-time
    # priority) read buffers the publisher had already reused: 433 corrupt POL messages in one
    # 60 s run, all rejected by the wire checks. Telemetry must not depend on a reader's pace.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    # A link to a peer learnt by gossip is opened once: if the TLS handshake and the user/password
    # exchange outlast Zenoh's 10 s default (a loaded two-core machine, real-time threads of another
    # system on both cores), the two peers stay unlinked for the whole run and, in peer-to-peer
    # routing, nothing flows between them. Give establishment time instead.
    conf.insert_json5("transport/unicast/open_timeout", json.dumps(_LINK_ESTABLISH_MS))
    conf.insert_json5("transport/unicast/accept_timeout", json.dumps(_LINK_ESTABLISH_MS))
    # A peer started before its hub listens dials again after 1, 2, 4 s by Zenoh's default: the
    # services of `pfc up` start together, so most of their first second went on that back-off.
    conf.insert_json5("connect/retry", json.dumps(_CONNECT_RETRY))
    if scouting_delay_ms is not None:
        conf.insert_json5("scouting/delay", json.dumps(int(scouting_delay_ms)))
    return conf


def open_session(
    zcfg: ZenohConfig, service: str, *, hub: bool | None = None, timeout_s: float = 10.0,
    scouting_delay_ms: int | None = None,
) -> zenoh.Session:
    """Open a session for ``service``; a client retries until a router answers or ``timeout_s``.

    ``scouting_delay_ms``: see :func:`zenoh_config` (default: Zenoh's 500 ms, which a
    one-shot command needs: its query goes out as soon as the session is open).
    """
    if os.environ.get("RUST_LOG"):
        # Zenoh's own log (e.g. the access-control decisions, docs/SECURITY.md) only on request
        zenoh.try_init_log_from_env()
    conf_args = (zcfg, service)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return zenoh.open(zenoh_config(*conf_args, hub=hub, scouting_delay_ms=scouting_delay_ms))
        except zenoh.ZError as exc:
            # peers come up without their hub (Zenoh retries in the background);
            # a client fails at once if the router is not there yet
            if time.monotonic() >= deadline:
                raise TransportError(
                    f"{service}: cannot open a Zenoh session ({zcfg.mode}, connect={zcfg.connect}): {exc}"
                ) from None
            time.sleep(0.2)


def require_link(session: zenoh.Session, zcfg: ZenohConfig, timeout_s: float = 5.0) -> None:
    """Wait until ``session`` has a link to at least one peer or router; raise a clear error if not.

    A Zenoh session opens without error when every link it tries is refused (wrong
    credentials, a certificate from another system): it just never links. Client
    commands call this so such a refusal is reported instead of silence.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        info = session.info
        if list(info.peers_zid()) or list(info.routers_zid()):
            return
        time.sleep(0.05)
    why = "nothing answers there"
    if zcfg.auth == "on":
        from services import security

        who = zcfg.credentials or os.environ.get(security.ENV_CREDENTIALS) or zcfg.credentials_dir
        why += (f", or the credentials were refused (zenoh.auth is on; credentials {who}: are they this "
                f"system's? `pfc up` prints the file to use)")
    else:
        why += ", or the system runs with zenoh.auth = \"on\" and this session has no credentials (--credentials FILE)"
    raise TransportError(f"no Zenoh link to {', '.join(zcfg.connect) or '(no endpoint)'} within {timeout_s:g} s: {why}")


def declare_publisher(session: zenoh.Session, key: str, qos: str = "loop") -> zenoh.Publisher:
    """A publisher with the QoS of a topic class (see :data:`QOS`)."""
    try:
        kwargs = QOS[qos]
    except KeyError:
        raise ValueError(f"unknown QoS class {qos!r}, expected one of {sorted(QOS)}") from None
    return session.declare_publisher(key, **kwargs)


def ring_subscriber(session: zenoh.Session, key: str, capacity: int = 4) -> zenoh.Subscriber:
    """A subscriber keeping the freshest ``capacity`` samples; poll it with ``try_recv()``."""
    return session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))


def declare_alive(session: zenoh.Session, keys: wire.Keys, service: str) -> zenoh.LivelinessToken:
    """Liveliness token ``alive/<service>`` (gone when the session closes or the process dies)."""
    return session.liveliness().declare_token(keys.alive(service))


def alive_services(session: zenoh.Session, keys: wire.Keys, timeout_s: float = 1.0) -> set[str]:
    """Names of the services whose liveliness token is present now."""
    names: set[str] = set()
    for reply in session.liveliness().get(keys.alive_all, timeout=timeout_s):
        if reply.ok is not None:
            names.add(wire.Keys.last_segment(reply.ok.key_expr))
    return names


def wait_for_alive(
    session: zenoh.Session, keys: wire.Keys, services: Iterable[str], timeout_s: float = 10.0,
    stop: threading.Event | None = None,
) -> bool:
    """Wait until every service in ``services`` has a liveliness token; False on timeout/stop."""
    wanted = set(services)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stop is not None and stop.is_set():
            return False
        if wanted <= alive_services(session, keys, timeout_s=0.5):
            return True
        time.sleep(0.05)
    return False


# --------------------------------------------------------------------------- signals and logs
#: seconds a service may take from "stop requested" to process exit (closing its session, joining
#: workers, interpreter teardown); past it the stacks of all threads go to stderr and the process
#: exits with :data:`EXIT_SHUTDOWN_TIMEOUT`, so a stuck close can never leave a process behind
SHUTDOWN_BUDGET_S = 5.0
#: exit status of a service whose shutdown overran :data:`SHUTDOWN_BUDGET_S` (faulthandler's exit)
EXIT_SHUTDOWN_TIMEOUT = 1


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (main thread only) so loops can exit and close sessions.

    SIGUSR1 prints the stack of every thread to stderr without stopping anything
    (``kill -USR1 PID`` on a service that looks stuck).
    """
    if threading.current_thread() is not threading.main_thread():
        return

    def _handler(signum, _frame):  # noqa: ARG001 - signal handler signature
        arm_shutdown_watchdog()  # the budget runs from the request, through the loop's exit
        # Not stop.set() here: the handler runs in the main thread between two bytecodes, possibly
        # inside that thread's own stop.wait(), holding the event's lock, and set() would wait for it
        # forever (seen: a wind ID that never exited). A thread of its own waits its turn for the lock.
        try:
            _thread.start_new_thread(stop.set, ())
        except RuntimeError:  # no new threads once the interpreter is finalising: nothing waits on stop then
            stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _handler)
    faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)


_watchdog_armed = False


def arm_shutdown_watchdog(budget_s: float = SHUTDOWN_BUDGET_S) -> None:
    """From now on the process has ``budget_s`` to exit; then its stacks are dumped and it exits.

    Armed by a stop signal, or when a service's main loop returns by itself; a
    second call keeps the first deadline. faulthandler's timer is a C thread that
    stays armed through ``atexit`` handlers and most of interpreter finalisation,
    the places where a session or a worker pool can block an exit; a dump names
    the culprit in the log.
    """
    global _watchdog_armed
    if _watchdog_armed:
        return
    _watchdog_armed = True
    faulthandler.dump_traceback_later(budget_s, exit=True)


class FrameLogger(logging.LoggerAdapter):
    """A logger whose every line carries the service's current frame number (``frame``)."""

    def __init__(self, logger: logging.Logger):
        super().__init__(logger, {})
        self.frame: int = -1

    def process(self, msg, kwargs):
        kwargs.setdefault("extra", {})["frame"] = self.frame
        return msg, kwargs


def get_logger(service: str, level: int | str | None = None) -> FrameLogger:
    """stderr logger ``pfc.<service>``: ``time service[pid] frame=N LEVEL: message``."""
    logger = logging.getLogger(f"pfc.{service}")
    if not logger.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(
            logging.Formatter("%(asctime)s %(name)s[%(process)d] frame=%(frame)s %(levelname)s: %(message)s")
        )
        logger.addHandler(h)
        logger.propagate = False
    logger.setLevel(level or os.environ.get("PFC_LOG_LEVEL", "INFO"))
    return FrameLogger(logger)


# --------------------------------------------------------------------------- client side
def query(
    session: zenoh.Session, selector: str, payload: bytes | None = None, timeout_s: float = 3.0
) -> list[tuple[str, bytes, bool]]:
    """All replies to a query as ``(key, payload bytes, ok)`` (``ok`` False for error replies)."""
    out: list[tuple[str, bytes, bool]] = []
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
    for reply in session.get(selector, **kwargs):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True))
        else:
            out.append((selector, reply.err.payload.to_bytes(), False))
    return out


def request(
    session: zenoh.Session, keys: wire.Keys, req: wire.ControllerRequest | wire.ValueRequest | wire.LoopRequest,
    timeout_s: float = 3.0,
) -> wire.ControlReply:
    """Send a control request to ``control/<req.type>`` and return the fast loop's reply."""
    replies = query(session, keys.control(req.type), wire.encode_request(req), timeout_s)
    if not replies:
        raise TransportError(f"no reply from {keys.control(req.type)} within {timeout_s} s (is the fast loop running? "
                             "with authentication on, only an operator's requests reach it)")
    _, payload, ok = replies[0]
    if not ok:
        return wire.ControlReply(request=req.type, applied=False, reason=payload.decode(errors="replace"))
    return wire.decode_reply(payload)


def get_status(session: zenoh.Session, keys: wire.Keys, service: str = "*", timeout_s: float = 2.0) -> dict[str, dict]:
    """Status maps of the services answering ``status/<service>`` (``*``: all)."""
    selector = keys.status_all if service == "*" else keys.status(service)
    out: dict[str, dict] = {}
    for key, payload, ok in query(session, selector, None, timeout_s):
        name = wire.Keys.last_segment(key)
        if not ok:
            out[name] = {"error": payload.decode(errors="replace")}
            continue
        try:
            out[name] = wire.decode_status(payload)
        except wire.WireError as exc:
            out[name] = {"error": str(exc)}
    return out


# --------------------------------------------------------------------------- service base
QueryHandler = Callable[[zenoh.Query], bytes]
SampleHandler = Callable[[zenoh.Sample], None]


class Service:
    """Base of every long-running process.

    Gives: a session opened from ``cfg.zenoh``, the loop's :class:`~services.wire.Keys`,
    a liveliness token, a ``status/<name>`` queryable, a control thread that
    drains the registered queryables/subscriptions and runs their handlers
    (outside Zenoh callbacks), reject counters, a frame-tagged logger, and
    a clean shutdown on SIGINT/SIGTERM.

    Subclasses implement :meth:`run` (returns when ``self.stop`` is set) and
    may extend :meth:`status`. Use :meth:`main` as the process entry point.
    """

    #: control-thread poll period when nothing is pending (s); every wake-up takes the
    #: GIL from the service's main loop, so not faster than control traffic needs
    control_poll_s = 0.005
    #: how often the control thread looks for new Zenoh threads to move to real time (s)
    realtime_sweep_s = 1.0
    #: whether the service is on the frame path (the bench, the fast loop): it may then
    #: run under SCHED_FIFO, per ``cfg.scheduling`` (:meth:`enter_realtime`)
    frame_path = False

    def __init__(self, cfg: PfcConfig, name: str, *, hub: bool | None = None):
        self.cfg = cfg
        self.name = name
        self.keys = wire.Keys(cfg.zenoh.loop)
        self.log = get_logger(name)
        self.stop = threading.Event()
        self.rejects: Counter[str] = Counter()
        self.started_unix = time.time()
        self.state = "starting"
        self._hub = hub
        self._queryables: list[tuple[str, Any, QueryHandler]] = []
        self._subscriptions: list[tuple[str, Any, SampleHandler]] = []
        self._control_thread: threading.Thread | None = None
        self._token = None
        self.session: zenoh.Session | None = None
        # "fifo" once the frame path runs under SCHED_FIFO, "off", or why it could not
        self.realtime = "off"
        self._rt_io: int | None = None
        self._rt_main: int | None = None
        self._rt_done: dict[int, int | None] = {}
        # a slow service's Zenoh threads leave SCHED_IDLE (scheduling.lift_idle_io_threads); None: not done
        sc = cfg.scheduling
        self._io_lifted: set[int] | None = (
            set() if not self.frame_path and sc.slow_services_io == "normal" and sc.resolved(cfg.bench.clock) == "idle"
            else None)
        self.cpu: int | None = None  # the core a real-time frame-path process keeps (scheduling.cpus)
        self._latency_fd: int | None = None  # the PM QoS request held (scheduling.hold_cpu_wakeup_latency)

    # ------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the session, declare the status queryable and liveliness token, start the control thread."""
        self._check_realtime()
        # Zenoh's threads started while the session opens inherit the real-time policy;
        # those it starts later are moved by the control thread (scheduling.promote_realtime)
        with scheduling.realtime_section(self._rt_io):
            self.session = open_session(self.cfg.zenoh, self.name, hub=self._hub,
                                        scouting_delay_ms=SERVICE_SCOUTING_DELAY_MS)
        self.add_queryable(self.keys.status(self.name), lambda q: wire.encode_status(self.name, self.status()))
        self.setup()
        self._promote_io_threads()
        self._lift_io_threads()
        self._control_thread = threading.Thread(target=self._control_loop, name=f"{self.name}-control", daemon=True)
        self._control_thread.start()
        self._token = declare_alive(self.session, self.keys, self.name)
        self.log.info("alive on %s (mode %s)", self.keys.alive(self.name), self.cfg.zenoh.mode)

    def setup(self) -> None:
        """Declare publishers/subscribers/queryables (called by :meth:`open`, before the token)."""

    # ------------------------------------------------------------ real time
    def _check_realtime(self) -> None:
        sc = self.cfg.scheduling
        if not (self.frame_path and sc.wants_realtime(self.cfg.bench.clock)):
            return
        why = scheduling.realtime_available()
        if why:
            if sc.realtime == "on":
                raise TransportError(f"scheduling.realtime = \"on\" but SCHED_FIFO is {why}")
            self.realtime = f"unavailable: {why}"
            self.log.warning("running without real-time priority: SCHED_FIFO is %s; frames will be late "
                             "whenever other work takes the cores (scheduling.realtime = \"off\" silences this)",
                             why)
            return
        scheduling.single_threaded_math()  # no pool worker busy-waiting at real-time priority
        self._rt_io = sc.io_rt_priority
        self._rt_main = self.realtime_main_priority()
        self.realtime = "fifo"
        if sc.cpus == "auto":
            requested = sc.fastloop_cpu if self.name == "fastloop" else sc.bench_cpu
            try:
                self.cpu = scheduling.frame_path_cpu(self.name, scheduling.usable_cpus(), requested)
            except ValueError as exc:
                raise TransportError(f"scheduling.{self.name}_cpu: {exc}") from None

    def realtime_main_priority(self) -> int:
        """``SCHED_FIFO`` priority of the main loop and the other Python threads (below Zenoh's)."""
        return self.cfg.scheduling.loop_rt_priority

    def _promote_io_threads(self) -> None:
        if self._rt_io is None:
            return
        try:
            # the other Python threads (control, callbacks) one below the main loop: on a pinned core
            # a real-time thread of equal priority is never preempted, and a control thread's
            # work would then hold the loop off its core for as long as it lasts
            scheduling.promote_realtime(self._rt_io, max(1, self._rt_main - 1), done=self._rt_done)
            if self.cpu is not None:
                scheduling.pin_threads(self.cpu)
        except OSError as exc:  # permission withdrawn: keep running, say so
            self.log.warning("could not move the service's threads to real time: %s", exc)
            self._rt_io = None
            self.realtime = f"lost: {exc}"

    def enter_realtime(self) -> None:
        """Run the calling thread (the service's main loop) under ``SCHED_FIFO``, if in use.

        Also holds the CPU wake-up latency request of ``scheduling.cpu_wakeup_latency_us``, if set,
        until :meth:`close` (logged).
        """
        if self._rt_io is None:
            return
        try:
            scheduling.set_realtime(self._rt_main)
        except OSError as exc:
            self.log.warning("could not run the main loop at real-time priority: %s", exc)
        want = self.cfg.scheduling.cpu_wakeup_latency_us
        if want is not None and self._latency_fd is None:
            self._latency_fd = scheduling.hold_cpu_wakeup_latency(want)
            if self._latency_fd is None:
                # not an error: most accounts may not, and the loop runs anyway (with slower wake-ups)
                self.log.info("CPU wake-up latency left to the power management (%s needs root; "
                              "scheduling.cpu_wakeup_latency_us = none silences this)", scheduling.CPU_LATENCY_DEVICE)
            else:
                self.log.info("holding the CPU wake-up latency at %d us while running", want)

    def run(self) -> None:  # pragma: no cover - abstract
        """The service's main loop; must return soon after ``self.stop`` is set."""
        raise NotImplementedError

    def close(self) -> None:
        """Stop the control thread, undeclare the token and close the session (idempotent)."""
        self.stop.set()
        if self._latency_fd is not None:
            os.close(self._latency_fd)  # the PM QoS request ends with it
            self._latency_fd = None
        if self._control_thread is not None and self._control_thread is not threading.current_thread():
            self._control_thread.join(timeout=2.0)
        if self._token is not None:
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
            self._token = None
        if self.session is not None:
            try:
                self.session.close()
            except zenoh.ZError:
                pass
            self.session = None

    def __enter__(self) -> "Service":
        """``with SomeService(cfg) as svc:`` opens the session (and the service's declarations)."""
        self.open()
        self.state = "running"
        return self

    def __exit__(self, *exc) -> None:
        self.state = "stopping"
        self.close()

    def main(self) -> int:
        """Process entry point: signals, open, run, close; returns the exit status."""
        install_stop_signals(self.stop)
        if self.cfg.zenoh.auth == "on":
            # before the first session: Zenoh's log is set up once per process (services/refusals.py)
            refusals.install(self.cfg.zenoh.refusals)
        try:
            self.open()
            self.state = "running"
            self.run()
            return 0
        except TransportError as exc:
            self.log.error("%s", exc)
            return 1
        finally:
            self.state = "stopping"
            arm_shutdown_watchdog()
            self.close()
            self.log.info("stopped")

    # ------------------------------------------------------------ status and rejects
    def status(self) -> dict:
        """Status map answered on ``status/<name>``; subclasses add their fields."""
        refused = refusals.counts()
        return {
            "state": self.state,
            "pid": os.getpid(),
            "uptime_s": round(time.time() - self.started_unix, 3),
            "frame": self.log.frame,
            "realtime": self.realtime,
            "cpu": self.cpu,
            # the session's Zenoh id: a client can tell whether it links to this process directly
            "zid": str(self.session.info.zid()) if self.session is not None else None,
            "rejected_total": sum(self.rejects.values()),
            "rejected": dict(self.rejects),
            # what Zenoh refused this process before any of its code saw it (links, ACL drops)
            "refusals": refusals.mode(),
            "refused_total": sum(refused.values()),
            "refused": refused,
        }

    def reject(self, source: str, err: Exception) -> None:
        """Count a rejected input (``source`` = input name) and log it without flooding the log."""
        reason = getattr(err, "reason", type(err).__name__)
        key = f"{source}:{reason}"
        self.rejects[key] += 1
        n = self.rejects[key]
        if n <= 3 or n in (10, 100, 1000) or n % 10000 == 0:
            self.log.warning("rejected %s (%s, %d so far): %s", source, reason, n, err)

    # ------------------------------------------------------------ control thread
    def add_queryable(self, key: str, handler: QueryHandler) -> None:
        """Answer queries on ``key`` with ``handler(query) -> reply bytes`` (run on the control thread)."""
        q = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
        self._queryables.append((key, q, handler))

    def add_subscription(self, key: str, handler: SampleHandler, capacity: int = 16) -> None:
        """Run ``handler(sample)`` on the control thread for each sample on ``key``."""
        s = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._subscriptions.append((key, s, handler))

    def _lift_io_threads(self) -> None:
        if self._io_lifted is None:
            return
        try:
            scheduling.lift_idle_io_threads(done=self._io_lifted)
        except PermissionError:
            self.log.info("Zenoh's threads stay at SCHED_IDLE (leaving it needs CAP_SYS_NICE)")
            self._io_lifted = None

    def _control_loop(self) -> None:
        self._promote_io_threads()  # this thread included
        next_sweep = time.monotonic() + self.realtime_sweep_s
        while not self.stop.is_set():
            if (self._rt_io is not None or self._io_lifted is not None) and time.monotonic() >= next_sweep:
                self._control_turn()
                self._promote_io_threads()
                self._lift_io_threads()
                next_sweep = time.monotonic() + self.realtime_sweep_s
            busy = False
            for key, q, handler in self._queryables:
                query_ = q.try_recv()
                if query_ is None:
                    continue
                busy = True
                self._control_turn()
                self._answer(key, query_, handler)
            for key, s, handler in self._subscriptions:
                sample = s.try_recv()
                if sample is None:
                    continue
                busy = True
                self._control_turn()
                try:
                    handler(sample)
                except Exception as exc:  # noqa: BLE001 - a bad input must never kill the service
                    self.reject(wire.Keys.last_segment(key), exc)
            if not busy:
                self.stop.wait(self.control_poll_s)

    def _control_turn(self) -> None:
        """Called on the control thread before each piece of its work; a frame-path service waits here
        for the moment its main loop leaves the interpreter free (the base class: at once)."""

    def _answer(self, key: str, query_: zenoh.Query, handler: QueryHandler) -> None:
        try:
            payload = handler(query_)
        except Exception as exc:  # noqa: BLE001
            self.reject(wire.Keys.last_segment(key), exc)
            payload = None
            err = f"{type(exc).__name__}: {exc}"
        try:
            if payload is not None:
                query_.reply(key, payload)
            else:
                query_.reply_err(err.encode())
        except zenoh.ZError as exc:
            self.log.warning("could not reply on %s: %s", key, exc)
        finally:
            query_.drop()
