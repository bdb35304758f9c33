"""CPU scheduling of the services: who runs first when the two cores are busy.

Three classes of work share a small machine, and Linux is told which is which:

* the **frame path** (the fast loop's thread, Zenoh's I/O threads in the fast
  loop and the bench, the simulated bench itself) runs under ``SCHED_FIFO``
  when the system allows it (:func:`promote_realtime`), as the real-time
  controllers of large telescopes do: a waking frame-path thread takes a core
  at once from anything else, and nothing of the normal class can hold it;
* ordinary work (control threads, the CLI) stays in the normal class;
* the **slow services** (wind ID, recorder, telemetry publisher, viewer) run
  at ``SCHED_IDLE`` or niced (:func:`background_priority`).

Why ``SCHED_FIFO`` and not only ``SCHED_IDLE`` below: an idle-class task is
still picked by the fair scheduler at a tick when it has slept long enough,
and it then keeps the core until the next tick or wake-up; a spinning loop
(never "waking") and Zenoh's threads waiting behind it lost milliseconds that
way (docs/BENCHMARKS.md, "Real-time loop"). A real-time thread is never
queued behind a fair-class one.

:class:`ArrivalPacer` is the fast loop's half of the bargain: with a
free-running bench the next slopes are due one frame period after the last,
so the loop sleeps until shortly before then and polls only across the
arrival, instead of holding a core at real-time priority all the time.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

#: Zenoh's runtime threads (tokio pools) are named after their pool: these take the frame path
ZENOH_THREAD_PREFIXES = ("rx-", "tx-", "acc-", "net-", "app-")


def _thread_ids() -> list[int]:
    """Ids of this process's threads now (empty where ``/proc`` is missing)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


def tight_timers(slack_ns: int = 1) -> None:
    """Make this thread's sleeps wake on time (Linux timer slack; threads started later inherit it).

    Linux lets a sleep end up to the timer slack (default 50 us) late, and a
    ``time.sleep`` of a few hundred us then wakes 50-100 us late: call this in
    the bench and the fast loop before the session opens, so their schedule
    sleeps and Zenoh's threads use exact timers. No effect (and no error) where
    ``prctl`` is missing.
    """
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, int(slack_ns), 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


#: environment that keeps a background process's numerical libraries on one thread each
BACKGROUND_THREAD_CAPS = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}


def return_freed_memory() -> bool:
    """Make glibc give freed large blocks back to the system; True if it took (Linux/glibc only).

    glibc raises its mmap threshold each time a large block is freed, after which
    blocks of that size come from the heap, where fragmentation keeps them
    resident: the wind ID (an 11 MB POL snapshot every identification) and the
    recorder (chunk and compression buffers) grew by tens of MB over a 10 minute
    run. A fixed threshold keeps every block above 128 kB mapped on its own and
    unmapped when freed. For the slow services only: on the frame path the
    trimming and re-mapping it brings cost page faults in every frame
    (docs/BENCHMARKS.md, "Real-time loop").
    """
    try:
        libc = _glibc()
        m_trim_threshold, m_mmap_threshold = -1, -3
        return bool(libc.mallopt(m_mmap_threshold, 128 * 1024)) and bool(libc.mallopt(m_trim_threshold, 256 * 1024))
    except (OSError, AttributeError):
        return False


_LIBC = None


def _glibc():
    """The C library, loaded once (raises OSError where there is no glibc)."""
    global _LIBC
    if _LIBC is None:
        import ctypes

        _LIBC = ctypes.CDLL("libc.so.6")
    return _LIBC


def trim_freed_memory() -> bool:
    """Hand the free pages inside glibc's heaps back to the system (``malloc_trim(0)``); True if any were.

    A fixed mmap threshold (:func:`return_freed_memory`) covers the large
    blocks; what it leaves resident are pages of small blocks freed after a
    burst (a recorder that caught up with a backlog of frames held as many
    small buffers): the heap's top cannot shrink past a block still in use, so
    without this the process keeps its high-water mark. For the slow services,
    between pieces of work: a call walks the heaps (measured: 8 ms to give back
    165 MB freed as 11 kB blocks, 25 µs with nothing to give back).
    """
    try:
        return bool(_glibc().malloc_trim(0))
    except (OSError, AttributeError):
        return False


def single_threaded_math() -> None:
    """Cap BLAS and numba thread pools to one thread (:data:`BACKGROUND_THREAD_CAPS`, ``threadpoolctl``).

    A slow service must not spread over both cores; on the frame path a pool's
    worker would be a real-time thread that busy-waits between calls, and the
    loop's matrices are too small to gain from a second thread anyway.
    """
    for k, v in BACKGROUND_THREAD_CAPS.items():
        os.environ.setdefault(k, v)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except Exception:  # noqa: BLE001 - optional: without it the environment caps apply to new pools
        pass


def background_priority(mode: str = "idle") -> bool:
    """Run this whole process at ``SCHED_IDLE`` (``mode="idle"``), or niced by 10 (``"nice"``); True if it took.

    ``mode`` is ``cfg.scheduling.resolved(cfg.bench.clock)`` in the services.

    For the slow services (wind ID, recorder, telemetry publisher, viewer). On
    two cores the fast loop keeps one core spinning and the bench and Zenoh's
    threads need the other at the moment a frame arrives. A ``nice 19``
    neighbour still takes its time slice first and costs the loop ~20 % of its
    frames; a ``SCHED_IDLE`` one is preempted at once (docs/BENCHMARKS.md,
    "Real-time loop"). Linux applies the policy per thread, so every thread
    that exists now is moved and those created later inherit it: call it
    first thing, before the Zenoh session opens. BLAS and numba thread pools
    are capped to one thread where they can still be (``threadpoolctl``; the
    environment caps in :data:`BACKGROUND_THREAD_CAPS` for pools not yet made).
    """
    if mode not in ("idle", "nice"):
        raise ValueError(f"background priority mode must be 'idle' or 'nice', got {mode!r}")
    single_threaded_math()
    ok = True
    policy = getattr(os, "SCHED_IDLE", None)
    if mode == "nice" or policy is None:
        try:
            os.nice(10)  # this thread; the threads created after it inherit it
        except OSError:
            return False
        return mode == "nice"
    for tid in _thread_ids() or [0]:
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(0))
        except OSError:
            ok = False
    return ok


def realtime_available() -> str:
    """``""`` if this process may use ``SCHED_FIFO``, else the reason it may not."""
    if not hasattr(os, "SCHED_FIFO"):
        return "no SCHED_FIFO on this platform"
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, before[0], before[1])
    except PermissionError:
        return "not permitted (needs CAP_SYS_NICE or an RLIMIT_RTPRIO above 0; in Compose: cap_add SYS_NICE)"
    except OSError as exc:
        return f"refused: {exc}"
    return ""


def set_realtime(priority: int, tid: int = 0) -> None:
    """Put thread ``tid`` (0: the calling thread) under ``SCHED_FIFO`` at ``priority`` (1-99)."""
    if not 1 <= int(priority) <= 99:
        raise ValueError(f"real-time priority must be 1-99, got {priority}")
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))


def set_normal(tid: int = 0) -> None:
    """Put thread ``tid`` (0: the calling thread) back in the normal (fair) class."""
    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def promote_realtime(io_priority: int, other_priority: int | None = None, *,
                     prefixes: tuple[str, ...] = ZENOH_THREAD_PREFIXES, done: dict[int, int | None] | None = None) -> int:
    """Move this process's threads to ``SCHED_FIFO``; how many were changed.

    Threads whose names start with ``prefixes`` (Zenoh's) go to
    ``io_priority``; with ``other_priority``, every other thread but the main
    one goes there (the control thread and the thread that runs Zenoh's
    Python callbacks: they share the GIL with the main loop, and a
    normal-class thread holding the GIL while real-time threads keep both
    cores would stall the loop behind it). Zenoh starts its threads lazily (a
    pool starts at its first use, for instance when the first link comes up)
    from whichever thread uses it first, and a new thread takes its name only
    once running, so neither inheritance nor one pass can be relied on: call
    this after the session is up and again from time to time. ``done`` maps
    each thread id to the priority it was given, between calls.
    Raises ``PermissionError`` when not allowed.
    """
    done = {} if done is None else done
    main = os.getpid()
    moved = 0
    for tid in _thread_ids():
        if tid == main:
            continue
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue  # the thread ended
        priority = io_priority if name.startswith(prefixes) else other_priority
        if priority is None or done.get(tid) == priority:
            continue
        try:
            set_realtime(priority, tid)
        except ProcessLookupError:
            continue
        done[tid] = priority
        moved += 1
    return moved


def lift_idle_io_threads(prefixes: tuple[str, ...] = ZENOH_THREAD_PREFIXES, *, done: set[int] | None = None) -> int:
    """Move this process's ``SCHED_IDLE`` Zenoh threads to the normal class; how many were moved.

    For the slow services: their Python threads stay at ``SCHED_IDLE``, but
    the threads that read their sockets must not. An idle-class reader runs
    only when a core has nothing else to do; while it waits, the sender's
    reliable publication (congestion control ``BLOCK``) waits for it, so one
    starved subscriber (the recorder) stalls the telemetry publisher and
    starves every other one (the wind ID) with it. In the normal class the
    readers empty the sockets into the service's bounded channels, where a
    slow service loses its own samples, counted, and no one else's. They are
    still below the whole real-time frame path. Zenoh starts threads lazily:
    call it after the session is up and again from time to time, with
    ``done`` keeping the threads already moved. Leaving ``SCHED_IDLE`` needs
    ``CAP_SYS_NICE`` (or an ``RLIMIT_NICE``): ``PermissionError`` otherwise.
    """
    done = set() if done is None else done
    moved = 0
    for tid in _thread_ids():
        if tid in done:
            continue
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
            if not name.startswith(prefixes):
                continue
            if os.sched_getscheduler(tid) == getattr(os, "SCHED_IDLE", -1):
                set_normal(tid)
                moved += 1
        except (OSError, ProcessLookupError) as exc:
            if isinstance(exc, PermissionError):
                raise
            continue  # the thread ended
        done.add(tid)
    return moved


#: Linux's PM QoS request for the CPU wake-up latency (held while its descriptor stays open)
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"


def hold_cpu_wakeup_latency(max_us: int, device: str = CPU_LATENCY_DEVICE) -> int | None:
    """Ask Linux to keep every CPU's wake-up latency at most ``max_us`` while this process lives.

    The request (``/dev/cpu_dma_latency``, PM QoS) lasts while the returned
    descriptor is open; it closes with the process. With ``0`` an idle CPU
    polls instead of halting: no deep C-state on hardware, and on a virtual
    machine whose idle driver halts the vCPU (``haltpoll``) no exit to the
    host, which may give the physical core to other work meanwhile and hand it
    back with cold caches. Costs power (an idle core spins). Returns the
    descriptor, or None where the device is missing or not writable (root
    only, by default).
    """
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError:
        return None
    try:
        os.write(fd, int(max_us).to_bytes(4, "little", signed=True))
    except OSError:
        os.close(fd)
        return None
    return fd


def usable_cpus() -> list[int]:
    """The CPUs this process may run on, sorted (empty where the platform cannot say)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def frame_path_cpu(role: str, usable: list[int], requested: int | None = None) -> int | None:
    """The CPU a frame-path process (``role`` ``"fastloop"`` or ``"bench"``) keeps to itself, or None.

    ``requested`` (from the configuration) wins and must be usable. Otherwise,
    with at least two usable CPUs, the fast loop takes the last and the bench
    the first, so the two never share one; with fewer there is nothing to gain.
    """
    if role not in ("fastloop", "bench"):
        raise ValueError(f"only the fast loop and the bench are pinned, not {role!r}")
    if requested is not None:
        if requested not in usable:
            raise ValueError(f"CPU {requested} is not usable by this process (usable: {usable or 'unknown'})")
        return int(requested)
    if len(usable) < 2:
        return None
    return usable[-1] if role == "fastloop" else usable[0]


def leave_loop_core(sched) -> int | None:
    """Keep every thread of this process, and those it starts, off the fast loop's core; that core, or None.

    For the slow services and the fast loop's telemetry publisher, with
    ``sched`` the ``[scheduling]`` section: acts when ``sched.cpus == "auto"``
    and ``sched.slow_services_cpus == "not_loop"`` and at least two CPUs are
    usable. The loop's core is the one :func:`frame_path_cpu` gives it. Work
    that runs on the loop's core while the loop sleeps between frames leaves
    it cold caches: its decode and step took 3-5x their back-to-back time with
    the slow services free to run there (docs/BENCHMARKS.md). Call it first
    thing, before any other thread exists.
    """
    if getattr(sched, "cpus", "off") != "auto" or getattr(sched, "slow_services_cpus", "all") != "not_loop":
        return None
    usable = usable_cpus()
    try:
        loop_cpu = frame_path_cpu("fastloop", usable, sched.fastloop_cpu)
    except ValueError:
        return None  # the loop's configured CPU is not ours to avoid
    others = set(usable) - {loop_cpu} if loop_cpu is not None else set()
    if not others:
        return None
    for tid in _thread_ids() or [0]:
        try:
            os.sched_setaffinity(tid, others)
        except (ProcessLookupError, OSError):
            continue
    return loop_cpu


def pin_threads(cpu: int) -> int:
    """Keep every thread of this process on ``cpu``; how many had to be moved.

    Under ``SCHED_FIFO`` Linux moves a real-time thread to the other core
    whenever a higher-priority one wakes where it runs; a frame then crosses
    cores several times and every stage starts with cold caches (docs/BENCHMARKS.md,
    "Cores of their own"). A process
    that keeps one core also keeps its caches. Threads started later by a
    pinned thread inherit the mask; call this again, like
    :func:`promote_realtime`, for those started elsewhere. Processes started
    before the call keep the mask they had.
    """
    moved = 0
    for tid in _thread_ids():
        try:
            if os.sched_getaffinity(tid) != {cpu}:
                os.sched_setaffinity(tid, {cpu})
                moved += 1
        except ProcessLookupError:
            continue  # the thread ended
    return moved


def thread_policy(tid: int = 0) -> str:
    """``"fifo:P"``, ``"idle"``, ``"normal"`` (or ``"other:N"``) for thread ``tid``."""
    policy = os.sched_getscheduler(tid)
    if policy == os.SCHED_FIFO:
        return f"fifo:{os.sched_getparam(tid).sched_priority}"
    if policy == getattr(os, "SCHED_IDLE", -1):
        return "idle"
    if policy == os.SCHED_OTHER:
        return "normal"
    return f"other:{policy}"


@contextlib.contextmanager
def realtime_section(priority: int | None) -> Iterator[None]:
    """Run the block with the calling thread at ``SCHED_FIFO`` ``priority`` (``None``: unchanged).

    Threads created inside the block inherit the policy; the thread's previous
    policy is restored on exit.
    """
    if priority is None:
        yield
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    set_realtime(priority)
    try:
        yield
    finally:
        os.sched_setscheduler(0, before[0], before[1])


class ArrivalPacer:
    """When the fast loop must be awake: from ``margin_ns`` before the next frame is due.

    The frames of a free-running bench come one ``period_ns`` apart. The pacer
    keeps the earliest arrival phase it has seen: an arrival before the
    expected time moves the schedule earlier at once, a later one moves it
    later by only 1/16 of the difference (late arrivals are jitter, not a new
    phase). After ``idle_periods`` periods with nothing the stream is taken as
    stopped and the loop naps ``idle_nap_ns`` at a time until frames come back,
    so a loop without a bench never holds a core.

    Parameters
    ----------
    period_ns : int
        Frame period of the bench (ns).
    margin_ns : int
        How long before the expected arrival the loop starts polling (ns):
        more than the wake-up latency of the machine plus the arrival jitter.
    idle_periods : float
        Periods past the expected arrival after which the stream counts as stopped.
    idle_nap_ns : int
        Nap length while no frame is expected (ns).
    """

    def __init__(self, period_ns: int, margin_ns: int, *, idle_periods: float = 4.0, idle_nap_ns: int = 200_000):
        if period_ns <= 0 or margin_ns < 0:
            raise ValueError(f"period_ns must be > 0 and margin_ns >= 0, got {period_ns}, {margin_ns}")
        self.period_ns = int(period_ns)
        self.margin_ns = int(margin_ns)
        self.idle_ns = int(idle_periods * period_ns)
        self.idle_nap_ns = int(idle_nap_ns)
        self.due_ns: int | None = None  # perf_counter_ns at which the next frame is expected

    def arrived(self, t_ns: int) -> None:
        """A frame was taken at ``t_ns`` (perf_counter_ns)."""
        due = self.due_ns
        if due is None or t_ns <= due or t_ns > due + self.period_ns:
            # first frame, an early one (a new, earlier phase), or a gap/restart: re-anchor
            anchor = t_ns
        else:
            anchor = due + (t_ns - due) // 16
        self.due_ns = anchor + self.period_ns

    def room_ns(self, now_ns: int) -> int | None:
        """Time left before the next frame is due (ns; negative once it is late), None with no stream:
        no frame taken yet, or none for ``idle_periods`` (the stream stopped)."""
        due = self.due_ns
        if due is None or now_ns - due > self.idle_ns:
            return None
        return due - now_ns

    def sleep_ns(self, now_ns: int) -> int:
        """How long to sleep before polling again (0: poll now)."""
        room = self.room_ns(now_ns)
        if room is None:
            return self.idle_nap_ns
        return max(0, room - self.margin_ns)
