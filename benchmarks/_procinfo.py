"""Small helpers the benchmark scripts share: a free loopback port, and a live process's CPU and memory."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

__all__ = ["free_port", "cpu_s", "rss_mb", "rss_growth", "rss_trend", "rss_floor_rise", "descendants", "start_cli"]

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int, children: bool = True) -> float | None:
    """CPU seconds (user + system, all threads) of a live process, from /proc.

    ``children``: with the CPU of the children it has waited for (a launcher that reaps its
    services at the end then shows their whole run as its own; ``False`` for its own share).
    """
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return round(sum(int(x) for x in fields[11 : 15 if children else 13]) / os.sysconf("SC_CLK_TCK"), 2)


def rss_mb(pid: int) -> float | None:
    """Resident memory (MB) of a live process, from /proc."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def rss_growth(samples: dict[str, list[tuple[float, float]]], after_s: float) -> dict[str, float]:
    """Per process, the last resident-memory sample minus the first one taken at or after ``after_s``.

    ``samples``: name -> ``[(seconds since start, MB), ...]``; the first ``after_s`` are start-up
    (imports, first buffers), not growth. Processes with fewer than two settled samples are left out.
    """
    out = {}
    for name, v in samples.items():
        settled = [mb for t, mb in v if t >= after_s]
        if len(settled) >= 2:
            out[name] = round(settled[-1] - settled[0], 1)
    return out


def _settled(samples: dict[str, list[tuple[float, float]]], after_s: float, at_least: int):
    """``(name, times, MB)`` of each process with at least ``at_least`` samples at or after ``after_s``."""
    for name, v in samples.items():
        settled = [(t, mb) for t, mb in v if t >= after_s]
        if len(settled) >= at_least:
            yield name, [t for t, _ in settled], [mb for _, mb in settled]


def rss_trend(samples: dict[str, list[tuple[float, float]]], after_s: float, per_s: float = 600.0) -> dict[str, float]:
    """Per process, the least-squares slope of its resident memory after ``after_s``, in MB per ``per_s``.

    Processes with fewer than three settled samples are left out.
    """
    out = {}
    for name, t, mb in _settled(samples, after_s, 3):
        tm, mm = sum(t) / len(t), sum(mb) / len(mb)
        var = sum((x - tm) ** 2 for x in t)
        slope = sum((x - tm) * (y - mm) for x, y in zip(t, mb)) / var if var > 0 else 0.0
        out[name] = round(slope * per_s, 1)
    return out


def rss_robust_trend(samples: dict[str, list[tuple[float, float]]], after_s: float,
                     per_s: float = 600.0) -> dict[str, float]:
    """Per process, the Theil-Sen slope of its resident memory after ``after_s``, in MB per ``per_s``.

    The median of the slopes between every pair of samples (``scipy.stats.theilslopes``): a steady
    rise moves it as it moves the least-squares slope, while a few samples taken in a transient
    peak (an identification's working set, a backlog being caught up) hardly do, and a
    least-squares slope swings with where in the run such a peak falls. A single step the process
    keeps does not move it either (most pairs lie on one level): :func:`rss_floor_rise` sees that.
    Processes with fewer than three settled samples are left out.
    """
    from scipy.stats import theilslopes

    return {name: round(float(theilslopes(mb, t).slope) * per_s, 1) if max(t) > min(t) else 0.0
            for name, t, mb in _settled(samples, after_s, 3)}


def rss_floor_rise(samples: dict[str, list[tuple[float, float]]], after_s: float) -> dict[str, float]:
    """Per process, its lowest resident memory over the last third of the samples after ``after_s``
    minus its lowest over the first third (MB).

    A leak raises the lowest level; memory that swings with the work (buffers taken and given
    back each identification) moves the trend but not, or much less, this. Processes with fewer
    than six settled samples are left out.
    """
    out = {}
    for name, _, mb in _settled(samples, after_s, 6):
        third = len(mb) // 3
        out[name] = round(min(mb[-third:]) - min(mb[:third]), 1)
    return out


def descendants(root: int) -> dict[int, list[str]]:
    """The live descendants of process ``root`` (not itself), pid -> command line, from /proc."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    tree, frontier = set(), [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p and c not in tree]
        tree.update(kids)
        frontier += kids
    out = {}
    for pid in sorted(tree):
        try:
            out[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")[:-1]
        except OSError:
            continue
    return out


def start_cli(procs: list, log_path: Path, *args: str, name: str) -> subprocess.Popen:
    """Start ``python -m services.cli ARGS`` in a session of its own, output to ``log_path``.

    ``(name, process)`` is appended to ``procs``, which the caller stops in reverse order.
    """
    with open(log_path, "wb") as log:
        p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"), cwd=REPO, start_new_session=True)
    procs.append((name, p))
    return p
