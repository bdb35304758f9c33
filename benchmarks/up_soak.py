"""Soak of the whole launcher: ``pfc up --record`` at a free-running frame rate, every process's memory.

``benchmarks/loop_latency.py`` starts the services one by one; this script runs what an operator
runs, ``pfc up --record FILE``, so the launcher itself (its supervisor, its observer session and
status line) is measured with the services it starts. Every 5 s it samples the resident memory and
CPU time of ``pfc up`` and of each of its descendants (bench, fast loop and its telemetry
publisher, wind ID and its worker, recorder), and at the end prints per process, after start-up
(60 s, or a third of a short run), the memory's trend (Theil-Sen and least squares), the rise of
its lowest level, its last-minus-first growth and range, and the CPU share; then the launcher's
summary and the recording's gaps as the file reports them.

Usage::

    python benchmarks/up_soak.py --duration 600 --rate 1000 --out DIR   # the 10-minute soak
    python benchmarks/up_soak.py --duration 60                          # a short look

Criterion (docs/BENCHMARKS.md, "The launcher's soak"): < 5 MB growth per process over 10 minutes
at 1 kHz, judged on the Theil-Sen trend (the median of the slopes between every pair of samples)
and on the rise of the lowest level (last third of the run against the first). A steady leak
shows in every statistic printed, a step the process keeps in the lowest level's rise (the median
slope is that of the pairs on one level); a process whose memory peaks with its work
(the wind ID's worker by ~300 MB per identification, the wind ID by its snapshot, the recorder for
the seconds it catches up with a backlog) makes "last minus first" a coin toss and swings the
least-squares slope with where the peaks fall, while the two criteria hardly move. Nothing is
asserted here; ``--out`` keeps the config, the launcher's output, the services' logs, the
recording and ``soak.json`` (every sample).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _procinfo import cpu_s, descendants, rss_floor_rise, rss_growth, rss_mb, rss_robust_trend, rss_trend  # noqa: E402

from services.config import dump_config_toml  # noqa: E402

GROWTH_LIMIT_MB = 5.0
SAMPLE_S = 5.0


def soak_config(base: Path, rate_hz: float) -> str:
    """``base`` with the bench free-running at ``rate_hz`` (the launcher's other settings kept)."""
    d = tomllib.loads(base.read_text())
    d.setdefault("system", {})["frame_rate_hz"] = float(rate_hz)
    d.setdefault("bench", {})["clock"] = "free"
    return dump_config_toml(d)


def process_name(cmdline: list[str]) -> str:
    """A short name for one process of the launcher's tree, from its command line."""
    if "serve" in cmdline and cmdline.index("serve") + 1 < len(cmdline):
        return cmdline[cmdline.index("serve") + 1]
    if "services.telemetry_publisher" in cmdline:
        return "telemetry"
    if any("multiprocessing" in part for part in cmdline):
        return "worker"  # a slow service's worker process (the wind ID's identifications)
    if "up" in cmdline:
        return "up"
    return os.path.basename(cmdline[0]) if cmdline else "?"


def recording_gaps(path: Path) -> dict[str, int] | str:
    """Frames missing per recorded stream, from the file's own gap tables (docs/RECORDING.md)."""
    from services.recording import RecordingError, recording_completeness

    try:
        return dict(recording_completeness(path).frames_missing)
    except RecordingError as exc:
        return str(exc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(REPO / "configs" / "paper.toml"))
    ap.add_argument("--duration", type=float, default=600.0, help="seconds of pfc up (the soak: 600)")
    ap.add_argument("--rate", type=float, default=1000.0, help="free-running frame rate (Hz)")
    ap.add_argument("--out", help="directory for the config, logs, recording and soak.json (default: a new one)")
    a = ap.parse_args(argv)
    if a.duration <= 0:
        raise SystemExit("--duration: must be > 0 s")
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pfc-up-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "soak.toml"
    cfg_path.write_text(soak_config(Path(a.config), a.rate))
    rec = out / "soak.h5"
    rec.unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "services.cli", "up", "--config", str(cfg_path), "--record", str(rec),
           "--duration", str(a.duration), "--quiet", "--logs", str(out / "logs")]
    print(f"pfc up --record for {a.duration:.0f} s at {a.rate:.0f} Hz (free-running bench); output in {out}",
          flush=True)
    samples: dict[str, list[tuple[float, float]]] = {}  # name -> (s, RSS MB)
    cpu_samples: dict[str, list[tuple[float, float]]] = {}  # name -> (s, CPU s so far)
    with open(out / "up.log", "wb") as log:
        up = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                              env=dict(os.environ, PYTHONUNBUFFERED="1"))
        t0 = time.monotonic()
        next_print = t0 + 60.0
        names: dict[int, str] = {}  # pid -> its name in the samples (a second process of one name: name[pid])
        try:
            while up.poll() is None:
                t = round(time.monotonic() - t0, 1)
                for pid, cmdline in {up.pid: ["up"], **descendants(up.pid)}.items():
                    if pid not in names:
                        name = process_name(cmdline)
                        names[pid] = name if name not in names.values() else f"{name}[{pid}]"
                    mb, cpu = rss_mb(pid), cpu_s(pid, children=False)  # each process's own share
                    if mb is not None:
                        samples.setdefault(names[pid], []).append((t, mb))
                    if cpu is not None:
                        cpu_samples.setdefault(names[pid], []).append((t, cpu))
                if time.monotonic() >= next_print:
                    next_print += 60.0
                    now = {k: v[-1][1] for k, v in samples.items() if v and v[-1][0] == t}
                    print(f"  {t:6.0f} s  RSS MB: {now}", flush=True)
                time.sleep(SAMPLE_S)
        except KeyboardInterrupt:
            os.killpg(up.pid, signal.SIGINT)  # pfc up stops its services and prints its summary
        finally:
            try:
                up.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
    settle_s = min(60.0, a.duration / 3)
    growth = rss_growth(samples, settle_s)
    trend = rss_trend(samples, settle_s, per_s=600.0)
    robust = rss_robust_trend(samples, settle_s, per_s=600.0)
    floor = rss_floor_rise(samples, settle_s)
    ranges = {k: (min(mb for t, mb in v if t >= settle_s), max(mb for t, mb in v if t >= settle_s))
              for k, v in samples.items() if any(t >= settle_s for t, _ in v)}
    cores = {}  # CPU share after start-up, in cores
    for name, v in cpu_samples.items():
        settled = [(t, c) for t, c in v if t >= settle_s]
        if len(settled) >= 2 and settled[-1][0] > settled[0][0]:
            cores[name] = round((settled[-1][1] - settled[0][1]) / (settled[-1][0] - settled[0][0]), 3)
    gaps = recording_gaps(rec)
    summary = (out / "up.log").read_text(errors="replace")[-3000:]  # --quiet: the launcher prints its summary only
    (out / "soak.json").write_text(json.dumps({
        "duration_s": a.duration, "rate_hz": a.rate, "exit_status": up.returncode, "settle_s": settle_s,
        "rss_mb": samples, "cores_after_start_up": cores, "rss_growth_mb": growth,
        "rss_trend_mb_per_10_min": trend, "rss_robust_trend_mb_per_10_min": robust, "rss_floor_rise_mb": floor, "rss_range_mb": ranges,
        "recording_gaps": gaps,
        "logs_dir_exists": (out / "logs").is_dir(),
    }, indent=1))
    print(f"pfc up exit status {up.returncode}; its output:\n{summary.rstrip()}")
    print(f"RSS after start-up ({settle_s:.0f} s), MB: the trend (Theil-Sen slope, per 10 min; the criterion), "
          f"the least-squares slope, the rise of the lowest level (last third against first third), the last "
          f"sample minus the first, the range; the trend and the lowest level against < {GROWTH_LIMIT_MB}")
    for name in sorted(trend):  # three or more samples after start-up (growth and range need fewer)
        lo, hi = ranges[name]
        rise = floor.get(name)
        marks = ["trend " + ("ok" if robust[name] < GROWTH_LIMIT_MB else "OVER"),
                 "lowest " + ("-" if rise is None else "ok" if rise < GROWTH_LIMIT_MB else "OVER")]
        print(f"  {name:14s} trend {robust[name]:+6.1f}   least squares {trend[name]:+7.1f}   "
              f"lowest {'-' if rise is None else f'{rise:+.1f}':>6s}   last - first {growth[name]:+7.1f}   "
              f"range {lo:.1f}-{hi:.1f}   {', '.join(marks)}")
    print(f"cores used after start-up: {cores}")
    print(f"recording gaps (frames missing per stream, from the file): {gaps}")
    print(f"logs folder {out / 'logs'} exists: {(out / 'logs').is_dir()}")
    return 0 if up.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
