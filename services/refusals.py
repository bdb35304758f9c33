"""Count what Zenoh refuses: links it does not admit, messages its access control drops.

Zenoh refuses silently: a link without the system's certificate or password never
opens, and the ACL (services/security.py) drops a message inside the session that
receives it, before any Python code sees it. eclipse-zenoh 1.10's Python binding
has no drop counter (its ``stats`` feature is not built into the wheel) and does
not forward Zenoh's log to Python's :mod:`logging` (the binding's log bridge is
commented out); its only log switch, ``zenoh.init_log_from_env_or(directives)``,
installs Rust's ``tracing`` formatter writing to the process's **stdout (fd 1)**.

So a process that counts refusals (:func:`install`, once, before its first session):

* points fd 1 at a pipe; a thread of the process drains it, counts the refusal
  lines (:class:`RefusalCounter`) and writes every other byte on to the original
  stdout (the service's log) — the process's own ``print`` output included;
* enables only the log targets that carry refusals:

  ``links`` (the default, ``[zenoh] refusals``)
      ``zenoh_link_tls::unicast`` at ``warn`` (a TLS handshake that failed: no
      certificate of the system's CA, or plain TCP on the TLS port) and
      ``zenoh_transport::unicast::establishment::accept`` at ``debug`` (a wrong
      user or password), and ``zenoh::net::runtime::orchestrator`` at ``debug``
      (a configured endpoint that closed our handshake, which Zenoh re-dials every
      second: ``link:redial``). None of these targets writes anything per message at
      these levels, so an admitted message costs nothing (benchmarks/acl_log_cost.py).
  ``all``
      also ``zenoh::net::routing::interceptor::access_control`` at ``trace``:
      every message the ACL drops, by identity, message type and key. Zenoh logs
      its *allowed* decisions at the same level under the same target
      (access_control.rs, 1.10.2: ``trace!`` for both arms of every decision), so
      no filter on target or level separates them: every admitted message is also
      formatted and written to the pipe, then discarded here. Measured: ~8 µs of
      CPU per admitted message crossing two sessions (docs/SECURITY.md, "Refusals").
      Not for a frame-path process at kHz rates unless that cost is accepted.

The counts are exact for what the enabled targets log: one line per refused
message (``all``), one per refused link attempt — a stranger's session retries,
so one stranger makes one count per attempt (``≥ 1``).
"""

from __future__ import annotations

import atexit
import fcntl
import os
import re
import sys
import threading
from collections import Counter

__all__ = ["MODES", "directives", "RefusalCounter", "install", "counts", "mode"]

#: what a process counts: nothing, refused links, refused links and ACL-dropped messages
MODES = ("off", "links", "all")

_LINK_DIRECTIVES = ("zenoh_link_tls::unicast=warn", "zenoh_transport::unicast::establishment::accept=debug",
                    "zenoh::net::runtime::orchestrator=debug")
#: a configured endpoint that answered this process's handshake with a close: a second link to a
#: peer already linked to it, which Zenoh re-dials every second (docs/ARCHITECTURE.md)
_REDIAL = b"Unable to connect to configured peer"
_ACL_TARGET = "zenoh::net::routing::interceptor::access_control"

# the labels of the nine decisions Zenoh's ACL computes, in this order, when it caches the
# permissions of a key expression (access_control.rs, compute_keyexpr_cache): those decisions
# are about message types that may never be sent, not about a message, and are not refusals
_CACHE_LABELS = (
    b"Query", b"Reply", b"Put", b"Delete", b"Declare/Undeclare Subscriber", b"Declare/Undeclare Queryable",
    b"Declare/Undeclare Liveliness Token", b"Liveliness Query", b"Declare Liveliness Subscriber",
)
_ACL_B = _ACL_TARGET.encode()
#: what a chunk of ACL lines holds besides allowed decisions: denials, cache computations, link refusals
_NOT_PLAIN = (b"unauthoriz", b"authorization error", b"caching permissions", b"zenoh_link_tls", b"UsrPwd")
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_THREAD = re.compile(rb"ThreadId\((\d+)\)")
_DECISION = re.compile(
    rb"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? "
    rb"(?P<verdict>is authorized to|is unauthorized to|has an authorization error to) "
    rb"(?P<label>.+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+?)(?::\s.*)?$"
)
_CACHING = re.compile(rb"caching permissions for `(?P<key>[^`]*)`")
_NAME = (re.compile(rb"CertCommonName\(([^)]*)\)"), re.compile(rb"Username\(([^)]*)\)"))


def directives(mode: str) -> str:
    """The ``tracing`` filter directives of a counting ``mode`` (``""`` for ``off``)."""
    if mode not in MODES:
        raise ValueError(f"refusals: unknown mode {mode!r}, expected one of {MODES}")
    if mode == "off":
        return ""
    parts = list(_LINK_DIRECTIVES)
    if mode == "all":
        parts.append(f"{_ACL_TARGET}=trace")
    return ",".join(parts)


def _should_log(n: int) -> bool:
    """Pass the n-th line of one kind on to the log: the first few, then rarely (never a flood)."""
    return n <= 3 or n in (10, 100, 1000) or n % 10000 == 0


class RefusalCounter:
    """Reads Zenoh's log text, counts refusals, returns what to pass on to the real log.

    Counter keys: ``link:tls`` (a TLS handshake refused), ``link:usrpwd`` (a user or
    password refused), ``link:redial`` (a configured endpoint that closed this process's
    handshake: Zenoh dials it again every second), ``acl:<identity>:<message>:<key>`` (a message the ACL dropped;
    ``<identity>`` is the remote's certificate name, ``<key>`` without ``pfc/<loop>/``).

    Pure bytes in, bytes out, so it is tested without a session; thread-safe reads of
    :meth:`snapshot`.
    """

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._partial = b""
        # thread id -> (key, index into _CACHE_LABELS) while that thread computes a cache
        self._caching: dict[bytes, tuple[bytes, int]] = {}
        # remote zid -> identity, learnt from the decisions that name the subject (a cached
        # decision names only the zid)
        self._who: dict[bytes, str] = {}

    def snapshot(self) -> dict[str, int]:
        """The counts so far, by key."""
        with self._lock:
            return dict(self.counts)

    def total(self) -> int:
        """Every refusal counted so far."""
        with self._lock:
            return sum(self.counts.values())

    def feed(self, data: bytes) -> bytes:
        """Take a chunk of log text; return the bytes to write on to the real stdout."""
        data = self._partial + data
        acl = _ACL_B in data
        # most chunks hold no refusal and no ACL line: passed on whole, no per-line work
        if not acl and b"zenoh_link_tls" not in data and b"UsrPwd" not in data and _REDIAL not in data:
            self._partial = b""
            return data
        cut = data.rfind(b"\n") + 1
        self._partial = data[cut:]
        body = data[:cut]
        lines = body.splitlines(keepends=True)
        if acl and not self._caching and not any(m in body for m in _NOT_PLAIN):
            # with refusals = "all" nearly every chunk: allowed decisions only (a line per admitted
            # message), dropped without being parsed; no cache is being computed, so no state to keep
            return b"".join([ln for ln in lines if _ACL_B not in ln])
        out = []
        for line in lines:
            keep = self._line(line)
            if keep:
                out.append(line)
        return b"".join(out)

    def flush(self) -> bytes:
        """What is left of an unfinished last line (at exit)."""
        rest, self._partial = self._partial, b""
        return rest

    # ------------------------------------------------------------ one line
    #: distinct counter keys kept; past it a refusal counts under ``<kind>:(other keys)``: a
    #: refused declaration's key expression is the sender's choice, and must not grow the map
    max_keys = 64

    def _count(self, key: str) -> bool:
        with self._lock:
            if key not in self.counts and len(self.counts) >= self.max_keys:
                key = key.split(":", 1)[0] + ":(other keys)"
            self.counts[key] += 1
            return _should_log(self.counts[key])

    def _line(self, raw: bytes) -> bool:
        """Count ``raw`` if it is a refusal; True if it goes on to the log."""
        if _ACL_B in raw:
            if b"Using cached result: " in raw and b" is authorized to " in raw:
                return False  # an admitted message (a cached decision is never part of a cache block)
            return self._acl(_ANSI.sub(b"", raw).rstrip())
        if b"zenoh_link_tls::unicast" in raw and b"WARN" in raw and b"Hint:" in raw:
            # the TLS listener's accept error (a handshake that failed), logged at warn
            return self._count("link:tls")
        if b"zenoh_transport::unicast::establishment::accept" in raw and b"UsrPwd" in raw:
            return self._count("link:usrpwd")
        if _REDIAL in raw and b"close message" in raw:
            # (a refused connection, the peer not listening yet, is not counted: start-up)
            return self._count("link:redial")
        return True

    def _acl(self, line: bytes) -> bool:
        tid_m = _THREAD.search(line)
        tid = tid_m.group(1) if tid_m else b""
        m = _CACHING.search(line)
        if m:
            self._caching[tid] = (m["key"], 0)
            return False
        d = _DECISION.search(line)
        if d is None:
            return True  # "Access control is enabled" and the like: the log keeps them
        zid, subject = d["zid"], d["subject"]
        if subject:
            for rx in _NAME:
                n = rx.search(subject)
                if n:
                    self._who[zid] = n.group(1).decode(errors="replace")
                    break
        if not d["cached"] and tid in self._caching:
            key, idx = self._caching[tid]
            label = d["label"]
            # one action per cached message type, in a fixed order, on the caching thread
            if d["key"] == key and label in _CACHE_LABELS[idx:]:
                j = _CACHE_LABELS.index(label, idx)
                if j == len(_CACHE_LABELS) - 1:
                    del self._caching[tid]
                else:
                    self._caching[tid] = (key, j)
                return False
            del self._caching[tid]  # not part of the cache: a decision about a message
        if d["verdict"] == b"is authorized to":
            return False
        who = self._who.get(zid, "?")
        key = d["key"].decode(errors="replace")
        parts = key.split("/", 2)
        if len(parts) == 3 and parts[0] == "pfc":
            key = parts[2]
        return self._count(f"acl:{who}:{d['label'].decode(errors='replace')}:{key}")


# --------------------------------------------------------------------------- the process's counter
_counter: RefusalCounter | None = None
_mode = "off"
_install_lock = threading.Lock()

_F_SETPIPE_SZ = 1031  # Linux fcntl: a larger pipe absorbs a drain thread that waits for the GIL


def install(mode: str) -> RefusalCounter | None:
    """Count this process's refusals from now on (idempotent; the first call's mode stays).

    Call it before the process opens its first Zenoh session: Zenoh's log can be set
    up once per process. ``RUST_LOG``, if set, is kept and extended with the counting
    targets, so an investigation's log still reaches the service's log.

    Returns
    -------
    RefusalCounter or None
        The process's counter; None for ``off``.
    """
    global _counter, _mode
    spec = directives(mode)
    with _install_lock:
        if _counter is not None or mode == "off":
            return _counter
        import zenoh

        sys.stdout.flush()
        real = os.dup(1)
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, _F_SETPIPE_SZ, 1 << 20)
        except OSError:  # not Linux, or above the system's limit: the default 64 KiB pipe
            pass
        os.dup2(w, 1)
        os.close(w)
        c = RefusalCounter()

        def _write(data: bytes) -> None:
            while data:
                try:
                    data = data[os.write(real, data):]
                except OSError:  # the log is gone (its reader closed): nothing to keep it for
                    return

        def _drain() -> None:
            while True:
                try:
                    chunk = os.read(r, 1 << 16)
                except OSError:
                    return
                if not chunk:
                    _write(c.flush())
                    return
                _write(c.feed(chunk))

        t = threading.Thread(target=_drain, name="zenoh-log", daemon=True)
        t.start()

        def _restore() -> None:
            # at exit: the process's last output must reach the log, so fd 1 goes back to it
            # (closing the pipe's last write end) and the drain thread empties the pipe
            try:
                sys.stdout.flush()
            except (OSError, ValueError):
                pass
            os.dup2(real, 1)
            t.join(timeout=1.0)  # within the shutdown budget (transport.SHUTDOWN_BUDGET_S)

        atexit.register(_restore)
        user = os.environ.get("RUST_LOG")
        if user:
            os.environ["RUST_LOG"] = f"{user},{spec}"
        zenoh.init_log_from_env_or(spec)
        _counter, _mode = c, mode
        return c


def counts() -> dict[str, int]:
    """This process's refusal counts (empty if it does not count)."""
    return _counter.snapshot() if _counter is not None else {}


def mode() -> str:
    """What this process counts: ``off``, ``links`` or ``all``."""
    return _mode
