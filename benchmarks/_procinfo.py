"""Small helpers the benchmark scripts share: a free loopback port, and a live process's CPU and memory."""

from __future__ import annotations

import os
import socket
from pathlib import Path

__all__ = ["free_port", "cpu_s", "rss_mb"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system, all threads, waited-for children) of a live process, from /proc."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return round(sum(int(x) for x in fields[11:15]) / os.sysconf("SC_CLK_TCK"), 2)


def rss_mb(pid: int) -> float | None:
    """Resident memory (MB) of a live process, from /proc."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None
