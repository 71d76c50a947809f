"""Load test of the live service: a separate publisher replays a three-phase log over Zenoh.

The issue "The live service" asks for real time and 5x real time with joint
states at 1 kHz and line detections of 30 points at 50 Hz, and for:

- p50/p99 of the per-frame update time (issue 14's goal: p99 <= 1 ms at 1x and
  5x; the CPU time of the same folds beside it);
- the latency from a line detection's publication to the first Estimate that
  includes it (goal p99 <= 10 ms at 5x, issue 14; 20 ms otherwise);
- messages dropped (goal 0 at real time);
- the service's CPU use;
- its resident memory over a simulated hour (goal: flat, under +50 MB).

For each speed the script starts a fresh ``eyesync serve`` process (peer on
``tcp/127.0.0.1:<free port>``, multicast scouting off, its own empty log
folder), waits for its liveliness token, and starts a publisher process (this
script with ``--publisher``) that connects to it and puts every message of the
log on ``eyesync/<robot>/<topic>`` at the time the log says it was received
(``log_time``: for a simdata log, the stamp plus the simulated transport
latency, 0.5 ms for joint states and 20 ms for camera images), divided by the
speed, sleeping to hold that schedule, with congestion control DROP (a robot
controller does not wait; ``--congestion block`` to change). The publisher
records how far behind schedule each put went out (its own ability to keep
up) and the wall time (``time.time()``) at which it put each line detection.

This process subscribes to ``estimate``: the n-th line detection published is
included in the first Estimate whose ``stats.line_detections`` (the count of
accepted line detections) is >= n; the latency is that Estimate's arrival here
minus the detection's put, both ``time.time()`` on one machine. Once the
publisher is done and the service has drained its queue, ``status`` gives the
counts received (dropped = published - received, less what is still queued,
plus ``dropped_queue_full``) and the update-time percentiles:
``frame_update_s`` (the time to fold one camera frame into the estimate) where
the service reports it, else ``update_s`` (one whole update: the full re-solve
of commit 8ee4d1f); the table says which. CPU is the service process's utime +
stime (``/proc/<pid>/stat``) over wall time, in % of one core; memory is its
VmRSS (``/proc/<pid>/status``) sampled every second, with a least-squares slope
against simulated time in MB per simulated hour; both also with the service's
child processes (its batch solver). The service is then stopped with SIGTERM
(it must exit 0). A service that takes nothing from its queue for
``--stall-timeout`` s is given up on (SIGTERM, then SIGKILL) and reported.

``--memory-hour`` (or ``--memory-minutes N``) instead publishes an hour (N
minutes) of simulated data as fast as the service keeps up: the log once, then
its line-following phase again and again with stamps and ``seq`` continued (an
even number of laps starts and ends at rest at the same pose, so the joint
stream stays continuous), pausing whenever more than ``--max-queue`` messages
published are not yet received (in Zenoh's channel or the service's queue), more
than ``--max-batch-backlog`` wait for its batch solver, or its ``status`` does not answer (congestion control
BLOCK: nothing may be lost); RSS is sampled against the simulated time
published, and its growth is also given from the end of a warm-up (5 simulated
minutes of the hour, or until the batch solver's line-frame window is full, the
first Estimate with frames summarized, if that is later). Opt-in: it can take long.

    python benchmarks/service_load.py                       # 1x and 5x, 60 s of simulated data
    python benchmarks/service_load.py --speeds 1 --duration 120
    python benchmarks/service_load.py --log LOG.mcap --speeds 1 5
    python benchmarks/service_load.py --memory-minutes 10   # or --memory-hour
    python benchmarks/service_load.py --speeds 5 --busy 1    # with another process keeping a core busy
    git archive 8ee4d1f | tar -x -C /tmp/old && \
    python benchmarks/service_load.py --service-repo /tmp/old --service-label "8ee4d1f"   # another version

Results go to ``benchmarks/results/service_load.json`` (``service_load_memory.json``
for the memory run) with the commit they came from.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads only slow them down

import argparse
import datetime as dt_module
import heapq
import json
import signal
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import zenoh  # noqa: E402

from provenance import command_line, git_describe, machine, nproc, write_json  # noqa: E402 (benchmarks/ is put on the path just above)
from eyesync.service.log import read_log  # noqa: E402
from eyesync.service.zenoh_io import INPUT_TOPICS, ZenohOptions, free_port, key  # noqa: E402

DEFAULT_JSON = "benchmarks/results/service_load.json"
DEFAULT_MEMORY_JSON = "benchmarks/results/service_load_memory.json"
JOINT_RATE_HZ = 1000.0
CAMERA_FPS = 50.0
LINE_POINTS = 30
PHASES_1_2_S = 20.7  # board views + test motion + the moves between them (measured at seed 7, 1 kHz)
SECONDS_PER_LAP = 1.84  # one 1-m pass at 0.7 m/s with its ramps and hold (measured: 30 laps ~ 55.2 s)
# Issue 14's goals: update p99 <= 1 ms at 1x and 5x, detection-to-estimate p99 <= 10 ms at 5x (20 ms otherwise).
GOALS = {"update_p99_s": 1e-3, "latency_p99_s": 20e-3, "latency_p99_5x_s": 10e-3, "dropped_at_1x": 0, "memory_growth_mb_per_hour": 50.0}
CLK_TCK = os.sysconf("SC_CLK_TCK")


# --- the log ----------------------------------------------------------------------------------


def make_log(out: Path, duration_s: float, seed: int) -> tuple[Path, dict]:
    """A three-phase simdata log of about ``duration_s`` simulated seconds at 1 kHz / 50 Hz / 30 points.

    The line following gets an even number of laps (at least 2), so it ends at
    rest where it started and can be looped seamlessly by the memory run.
    """
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.line import LineScenario, simulate_line

    laps = max(2, 2 * int(round(max(duration_s - PHASES_1_2_S, 0.0) / (2 * SECONDS_PER_LAP))))
    scenario = LineScenario(seed=seed, laps=laps, rate_hz=JOINT_RATE_HZ, fps=CAMERA_FPS, line_rows=LINE_POINTS)
    sim = simulate_line(scenario)
    log_path, _ = write_simulation(sim, out)
    return log_path, sim.truth


def read_truth(log_path: Path) -> dict | None:
    path = log_path.with_suffix(".truth.json")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def describe_log(log_path: Path) -> dict:
    """Counts by topic, simulated duration (s) and line points per detection of a log."""
    counts = {t: 0 for t in INPUT_TOPICS}
    first = last = None
    points = []
    for rec in read_log(log_path):
        counts[rec.topic] += 1
        first = rec.log_time_ns if first is None else first
        last = rec.log_time_ns
        if rec.topic == "camera/line":
            points.append(len(json.loads(rec.data)["points"]))
    return {"path": str(log_path), "counts": counts, "duration_s": (last - first) * 1e-9 if first else 0.0,
            "line_points_median": float(np.median(points)) if points else None,
            "line_points_min": int(min(points)) if points else None}


# --- the publisher process --------------------------------------------------------------------


def message_stream(records: list, sim_seconds: float | None, loop_start: float | None):
    """``(topic, t_rel_s, payload)`` in ``log_time`` order; ``t_rel_s`` from the first record.

    With ``sim_seconds``, after the whole log the records from the first joint
    state stamped at or after ``loop_start`` (robot clock; default: the first
    line detection's stamp) to the end of the log are repeated, stamps and
    log times shifted by the period P of that window, each topic's ``seq``
    continued by the window's span, until ``t_rel_s`` passes ``sim_seconds``.
    """
    t0 = records[0].log_time_ns
    original = ((rec.topic, (rec.log_time_ns - t0) * 1e-9, rec.data) for rec in records)
    if sim_seconds is None:
        yield from original
        return
    parsed = [(rec.topic, rec.log_time_ns, json.loads(rec.data)) for rec in records if rec.topic != "setup"]
    joints = [(lt, d["stamp"]) for topic, lt, d in parsed if topic == "joint_states"]
    if loop_start is None:
        loop_start = min((d["stamp"] for topic, _, d in parsed if topic == "camera/line"), default=joints[0][1])
    stamps = np.array([s for _, s in joints])
    a = min(int(np.searchsorted(stamps, loop_start)), len(stamps) - 1)
    period = float(stamps[-1] - stamps[a] + np.median(np.diff(stamps)))
    window = [(topic, lt, d) for topic, lt, d in parsed if lt >= joints[a][0]]
    span = {}
    for topic, _, d in window:
        lo, hi = span.get(topic, (d["seq"], d["seq"]))
        span[topic] = (min(lo, d["seq"]), max(hi, d["seq"]))
    span = {t: hi - lo + 1 for t, (lo, hi) in span.items()}

    def repetition(k: int):
        for topic, lt, d in window:
            t_rel = (lt - t0) * 1e-9 + k * period
            if t_rel > sim_seconds:
                return
            out = dict(d)
            out["stamp"] = d["stamp"] + k * period
            out["seq"] = d["seq"] + k * span[topic]
            yield topic, t_rel, json.dumps(out).encode()

    # Camera messages arrive up to their latency after the last joint state, so consecutive repetitions
    # overlap by a few ms: merged lazily by arrival time.
    first = (window[0][1] - t0) * 1e-9
    n_reps = max(0, int(np.ceil((sim_seconds - first) / period)))
    yield from heapq.merge(original, *(repetition(k) for k in range(1, n_reps + 1)), key=lambda m: m[1])


def _query_json(session, key_expr: str, timeout: float) -> dict | None:
    for reply in session.get(key_expr, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def publisher_main(args) -> int:
    """``--publisher``: replay the log to the service at ``--speed`` (0 = no schedule, only flow control)."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    records = sorted(read_log(args.log), key=lambda r: r.log_time_ns)
    congestion = zenoh.CongestionControl.BLOCK if args.congestion == "block" else zenoh.CongestionControl.DROP
    published = {t: 0 for t in INPUT_TOPICS}
    line_put_s = array("d")
    lag_s = array("f")
    paused_s = 0.0
    stalled = False
    last_received, last_change = -1, time.time()
    status_key = key(args.prefix, args.robot, "status")
    with zenoh.open(ZenohOptions(connect=[args.connect]).config()) as session:
        pubs = {t: session.declare_publisher(key(args.prefix, args.robot, t), congestion_control=congestion)
                for t in INPUT_TOPICS}
        t_wait = time.time()
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.time() - t_wait > 30.0 or stop.is_set():
                print("error: the service's subscribers did not appear within 30 s", flush=True)
                return 2
            time.sleep(0.02)
        t_start = time.time() + 0.2
        print(f"start {t_start:.6f}", flush=True)
        cpu0 = os.times()
        next_progress = 0.0
        next_check = time.time()
        t_rel = 0.0
        for topic, t_rel, payload in message_stream(records, args.sim_seconds, args.loop_start):
            if stop.is_set():
                break
            if args.speed > 0:
                target = t_start + t_rel / args.speed
                wait = target - time.time()
                if wait > 0:
                    time.sleep(wait)
                now = time.time()
                lag_s.append(now - target)
            else:
                now = time.time()
            if args.max_queue > 0 and now >= next_check:
                # Flow control of the memory run: hold off while the service's queue is long (or it cannot answer).
                t_pause = time.time()
                while not stop.is_set():
                    status = _query_json(session, status_key, 10.0)
                    progress = None if status is None else (sum(status["received"].values()),
                                                            status.get("batch_backlog", 0))
                    if progress is not None and progress != last_received:
                        last_received, last_change = progress, time.time()
                    # The whole service keeps up: what it has not taken in yet (published, not received: in
                    # Zenoh's channel or the service's queue), and what waits for the batch solver (which may be
                    # minutes behind when pushed faster than real time; its backlog is memory of the service).
                    if (status is not None
                            and sum(published.values()) - sum(status["received"].values()) <= args.max_queue
                            and status.get("batch_backlog", 0) <= args.max_batch_backlog):
                        break
                    if time.time() - last_change > args.stall_timeout:
                        stalled = True  # the service took nothing from its queue for that long: give up
                        break
                    time.sleep(0.2)
                paused_s += time.time() - t_pause
                if stalled:
                    print(f"stalled: the service ingested nothing for {args.stall_timeout:g} s", flush=True)
                    break
                now = time.time()
                next_check = now + 0.2
            if topic == "camera/line":
                line_put_s.append(now)
            pubs[topic].put(payload)
            published[topic] += 1
            if t_rel >= next_progress:
                print(f"progress {t_rel:.3f} {now:.6f}", flush=True)
                next_progress = t_rel + 1.0
        t_end = time.time()
        cpu1 = os.times()
        print(f"progress {t_rel:.3f} {t_end:.6f}", flush=True)
        for p in pubs.values():
            p.undeclare()
    lags = np.frombuffer(lag_s, dtype=np.float32).astype(float)
    result = {
        "published": published, "sim_seconds": t_rel, "t_start": t_start, "t_end": t_end,
        "wall_s": t_end - t_start, "interrupted": stop.is_set(), "paused_for_service_s": paused_s,
        "service_stalled": stalled,
        "cpu_pct": 100.0 * (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / max(t_end - t_start, 1e-9),
        "lag_s": percentiles(lags) if len(lags) else None,
        "lag_over_1ms": int(np.sum(lags > 1e-3)), "lag_over_20ms": int(np.sum(lags > 20e-3)),
        "line_put_s": list(line_put_s),
    }
    Path(args.out).write_text(json.dumps(result))
    print("done", flush=True)
    return 0


# --- the service process ----------------------------------------------------------------------


def serve_command(service_repo: Path = REPO) -> list[str]:
    """``eyesync serve`` run as a module in ``service_repo``.

    A tree from before the one import root (top-level ``clients``) is served from its own folder whatever
    the venv's editable install points to; a later tree is imported as ``eyesync``, i.e. from the venv's
    install, so another version of it is measured by running this script with that version's venv.
    """
    old_layout = (service_repo / "clients" / "cli.py").exists() and not (service_repo / "__init__.py").exists()
    return [sys.executable, "-m", "clients.cli" if old_layout else "eyesync.clients.cli", "serve"]


def _stat_fields(pid: int) -> list[str] | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()  # fields 3.. of proc_pid_stat(5)
    except OSError:
        return None


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` (s), from /proc/<pid>/stat."""
    fields = _stat_fields(pid)
    return None if fields is None else (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15


def process_tree(pid: int) -> list[int]:
    """``pid`` and its live descendants (the service runs its batch solves in a child process)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            fields = _stat_fields(int(entry))
            if fields is not None:
                children.setdefault(int(fields[1]), []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return out


def proc_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class Service:
    """``eyesync serve`` in its own process, on a free loopback port, with a fresh log folder."""

    def __init__(self, robot: str, prefix: str, workdir: Path, min_period: float, extra: list[str],
                 service_repo: Path = REPO):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_dir = Path(tempfile.mkdtemp(prefix="service-logs-", dir=workdir))  # empty: nothing to replay
        self.stderr_path = workdir / "service.stderr"
        self.cmd = serve_command(service_repo) + ["--robot", robot, "--prefix", prefix, "--listen", self.endpoint,
                                      "--log-dir", str(self.log_dir), "--min-period", f"{min_period:g}", *extra]
        self._stderr = open(self.stderr_path, "w")
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        self.proc = subprocess.Popen(self.cmd, cwd=service_repo, env=env, stdout=subprocess.PIPE, stderr=self._stderr,
                                     text=True)
        self.pid = self.proc.pid

    def wait_alive(self, session, alive_key: str, timeout: float = 60.0) -> float:
        """Seconds until the service's liveliness token is seen; raises RuntimeError if it dies or never shows."""
        t0 = time.time()
        while time.time() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"eyesync serve exited with {self.proc.returncode}: {self.stderr_tail()}")
            if any(r.ok is not None for r in session.liveliness().get(alive_key, timeout=0.5)):
                return time.time() - t0
            time.sleep(0.1)
        raise RuntimeError(f"eyesync serve showed no liveliness token within {timeout:g} s")

    def stop(self, timeout: float) -> tuple[int | None, float, str]:
        """SIGTERM, then wait up to ``timeout`` s (then SIGKILL): exit code (None if killed), seconds, stdout."""
        t0 = time.time()
        family = process_tree(self.pid)[1:] if self.proc.poll() is None else []
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=timeout)
            code = self.proc.returncode
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
            code = None
            for pid in family:  # the service's own children (its batch solver), if the kill left them
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self._stderr.close()
        return code, time.time() - t0, out or ""

    def stderr_tail(self, n: int = 2000) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        try:
            return self.stderr_path.read_text()[-n:]
        except OSError:
            return ""


class Publisher:
    """This script with ``--publisher``, its stdout lines ("start", "progress", "done") read by a thread."""

    def __init__(self, args, log_path: Path, endpoint: str, speed: float, out: Path, sim_seconds: float | None,
                 loop_start: float | None, max_queue: int):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--publisher", "--log", str(log_path),
               "--connect", endpoint, "--robot", args.robot, "--prefix", args.prefix, "--speed", f"{speed:g}",
               "--out", str(out), "--congestion", args.congestion, "--max-queue", str(max_queue),
               "--max-batch-backlog", str(args.max_batch_backlog),
               "--stall-timeout", f"{args.stall_timeout:g}"]
        if sim_seconds is not None:
            cmd += ["--sim-seconds", f"{sim_seconds:g}"]
        if loop_start is not None:
            cmd += ["--loop-start", repr(loop_start)]
        self.out = out
        self.t_start: float | None = None
        self.sim_progress = 0.0  # simulated seconds published so far
        self.lines: list[str] = []
        self.started = threading.Event()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            parts = line.split()
            if parts[:1] == ["start"]:
                self.t_start = float(parts[1])
                self.started.set()
            elif parts[:1] == ["progress"]:
                self.sim_progress = float(parts[1])
            else:
                self.lines.append(line.rstrip())
        self.started.set()

    def result(self) -> dict:
        self.proc.wait()
        self._reader.join(timeout=5)
        if self.proc.returncode != 0:
            raise RuntimeError(f"publisher exited with {self.proc.returncode}: {' | '.join(self.lines[-5:])}")
        return json.loads(self.out.read_text())

    def terminate(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()


class Sampler(threading.Thread):
    """Every ``period`` s: (wall, simulated seconds published, service RSS MB, service CPU s, and the same
    two for the service with its child processes)."""

    def __init__(self, pid: int, period: float, publisher: Publisher):
        super().__init__(daemon=True)
        self.pid, self.period, self.publisher = pid, period, publisher
        self.samples: list[tuple[float, float, float, float, float, float]] = []
        self._halt = threading.Event()

    def sample(self) -> tuple | None:
        rss, cpu = proc_rss_mb(self.pid), proc_cpu_s(self.pid)
        if rss is None or cpu is None:
            return None
        tree_rss = tree_cpu = 0.0
        for p in process_tree(self.pid):
            tree_rss += proc_rss_mb(p) or 0.0
            tree_cpu += proc_cpu_s(p) or 0.0
        s = (time.time(), self.publisher.sim_progress, rss, cpu, tree_rss, tree_cpu)
        self.samples.append(s)
        return s

    def run(self) -> None:
        while not self._halt.wait(self.period):
            self.sample()

    def stop(self) -> None:
        self._halt.set()
        self.join()


# --- figures ----------------------------------------------------------------------------------


def percentiles(x) -> dict | None:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return None
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()),
            "n": int(x.size)}


def detection_latencies(line_put_s, estimates: list[tuple[float, int]]) -> np.ndarray:
    """Latency (s) of each published line detection to the first Estimate that includes it (NaN: none did).

    ``estimates``: (arrival time, ``stats.line_detections``) in arrival order. The n-th
    detection put (1-based) is in the first Estimate whose count is >= n.
    """
    put = np.asarray(line_put_s, dtype=float)
    out = np.full(put.size, np.nan)
    if not estimates or put.size == 0:
        return out
    t_est = np.array([t for t, _ in estimates])
    count = np.maximum.accumulate(np.array([n for _, n in estimates]))
    idx = np.searchsorted(count, np.arange(1, put.size + 1), side="left")
    included = idx < len(count)
    out[included] = t_est[idx[included]] - put[included]
    return out


def memory_figures(samples: list[tuple], t_from: float, t_published: float, t_to: float, col: int = 2,
                   warmup_sim_s: float = 0.0) -> dict:
    """RSS (sample column ``col``) at the start/end/max of [t_from, t_to]; its slope against simulated time
    (MB per simulated hour) while the publisher ran, [t_from, t_published] (while draining, simulated time
    stands still); the growth after ``warmup_sim_s`` simulated seconds: the median RSS over the last stretch
    of simulated time against that over the first stretch past the warm-up (and, endpoints, last sample
    against the first past the warm-up)."""
    win = [s for s in samples if t_from <= s[0] <= t_to]
    if not win:
        return {"start_mb": None, "end_mb": None, "max_mb": None, "growth_mb": None, "slope_mb_per_sim_hour": None}
    rss = np.array([s[col] for s in win])
    pub = [s for s in win if s[0] <= t_published]
    sim_h = np.array([s[1] for s in pub]) / 3600.0
    slope = (float(np.polyfit(sim_h, [s[col] for s in pub], 1)[0])
             if len(pub) >= 3 and np.ptp(sim_h) > 0 else None)
    warm = next((s[col] for s in win if s[1] >= warmup_sim_s), None)
    # The level over a stretch of simulated time, not one sample: a batch solve's working set comes and goes
    # (+-50 MB in the child), and a sample taken inside one is not growth. Median of the samples over the
    # first `level_sim_s` after the warm-up against that of the last `level_sim_s` published.
    sim = np.array([s[1] for s in win])
    level_sim_s = min(300.0, max(0.25 * (sim.max() - warmup_sim_s), 0.0))
    first = rss[(sim >= warmup_sim_s) & (sim < warmup_sim_s + level_sim_s)]
    last = rss[sim >= sim.max() - level_sim_s]
    level_growth = float(np.median(last) - np.median(first)) if len(first) and len(last) else None
    return {"start_mb": float(rss[0]), "end_mb": float(rss[-1]), "max_mb": float(rss.max()),
            "growth_mb": float(rss[-1] - rss[0]), "slope_mb_per_sim_hour": slope,
            "warmup_sim_s": warmup_sim_s, "growth_after_warmup_mb": level_growth,
            "level_window_sim_s": level_sim_s,
            "growth_after_warmup_endpoints_mb": None if warm is None else float(rss[-1] - warm),
            "sim_seconds_covered": float(np.ptp(sim_h) * 3600.0) if len(pub) else 0.0, "n_samples": len(win)}


def _sim_at(samples: list[tuple], t_wall: float | None) -> float | None:
    """Simulated seconds published at wall time ``t_wall`` (the samples' own mapping), None when none."""
    if t_wall is None or not samples:
        return None
    wall = np.array([s[0] for s in samples])
    return float(np.interp(t_wall, wall, [s[1] for s in samples]))


def cpu_pct(samples, t_from: float, t_to: float, col: int = 3) -> float | None:
    """CPU seconds (sample column ``col``) per wall second over [t_from, t_to], in % of one core."""
    win = [s for s in samples if t_from <= s[0] <= t_to]
    if len(win) < 2 or win[-1][0] <= win[0][0]:
        return None
    return 100.0 * (win[-1][col] - win[0][col]) / (win[-1][0] - win[0][0])


# --- one run ----------------------------------------------------------------------------------


def wait_drained(session, status_key: str, estimates: list, timeout: float, stall_timeout: float,
                 proc) -> tuple[dict | None, str]:
    """Poll ``status`` until the queue is empty, nothing more arrives and the latest Estimate has every
    accepted line: "drained"; else "timeout", "stalled" (queue not shrinking for ``stall_timeout`` s),
    "no estimate" (the service solved nothing) or "service exited"."""
    t0 = last_change = time.time()
    last_received = last_depth = None
    status = None
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return status, "service exited"
        status = _query_json(session, status_key, 30.0) or status
        if status is not None:
            received, depth = sum(status["received"].values()), status["queue_depth"]
            lines = status["accepted"].get("camera/line", 0)
            latest = estimates[-1][1] if estimates else -1
            if depth == 0 and received == last_received and latest >= lines:
                return status, "drained"
            if depth == 0 and received == last_received and status.get("last_error") and not estimates:
                return status, "no estimate"
            if received != last_received or depth != last_depth:
                last_change = time.time()
            elif depth > 0 and time.time() - last_change > stall_timeout:
                return status, "stalled"
            last_received, last_depth = received, depth
        time.sleep(0.5)
    return status, "timeout"


def run_once(args, log_path: Path, speed: float, workdir: Path, sim_seconds: float | None = None,
             loop_start: float | None = None, max_queue: int = 0) -> dict:
    """One fresh service, one publisher at ``speed`` (0: as fast as the service keeps up); the figures."""
    # Memory growth is also given from the end of a warm-up (the first solves allocate once): 5 simulated
    # minutes of an hour, a quarter of a shorter run, or longer, until the batch window is full (below).
    duration = sim_seconds or 0.0
    warmup_sim_s = min(300.0, 0.25 * duration)
    workdir.mkdir(parents=True, exist_ok=True)
    service = Service(args.robot, args.prefix, workdir, args.min_period, args.service_arg or [], args.service_repo)
    alive_key, status_key = (key(args.prefix, args.robot, t) for t in ("alive", "status"))
    estimates: list[tuple[float, int]] = []
    first_summary: list[float | None] = [None]  # wall time of the first Estimate with line frames summarized

    def on_estimate(sample) -> None:
        t = time.time()
        try:
            stats = json.loads(sample.payload.to_bytes())["stats"]
            n = int(stats["line_detections"])
        except (ValueError, KeyError, TypeError):
            return
        estimates.append((t, n))
        if first_summary[0] is None and stats.get("line_frames_summarized"):
            first_summary[0] = t  # the batch window full: its oldest frames summarized (bounded from here on)

    publisher = sampler = None
    # --busy: processes that keep cores busy (a machine doing other work), from before the publisher to the end
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    drained = "not reached"
    out: dict = {"speed": speed if speed > 0 else "as fast as the service keeps up",
                 "service_cmd": ["python"] + service.cmd[1:]}  # not this machine's interpreter path
    try:
        with zenoh.open(ZenohOptions(connect=[service.endpoint]).config()) as session:
            sub = session.declare_subscriber(key(args.prefix, args.robot, "estimate"), on_estimate)
            out["service_start_s"] = service.wait_alive(session, alive_key)
            # Alive, it takes messages (nothing is lost), but its batch solver is ready ~1.6 s later (imports,
            # compiled kernels): at 5x a log's board phase (~1.5 s) is over by then, and its first line frames
            # had waited 1-3 s for a first answer. The figures here are of a ready service: wait for it.
            t_ready = time.time()
            while time.time() - t_ready < 60.0 and not _ready(_query_json(session, status_key, 5.0) or {}):
                time.sleep(0.05)
            out["service_ready_s"] = out["service_start_s"] + time.time() - t_ready
            publisher = Publisher(args, log_path, service.endpoint, speed, workdir / "publisher.json", sim_seconds,
                                  loop_start, max_queue)
            sampler = Sampler(service.pid, args.sample_period, publisher)
            if not publisher.started.wait(60.0) or publisher.t_start is None:
                raise RuntimeError(f"publisher did not start: {' | '.join(publisher.lines[-5:])}")
            while time.time() < publisher.t_start:
                time.sleep(0.005)
            sampler.sample()
            sampler.start()
            pub = publisher.result()
            t_published = time.time()
            sampler.sample()
            status, drained = wait_drained(session, status_key, estimates, args.drain_timeout, args.stall_timeout,
                                           service.proc)
            t_drained = time.time()
            sampler.sample()
            sampler.stop()
            sub.undeclare()
    finally:
        for b in busy:
            b.kill()
            b.wait()
        try:
            if publisher is not None:
                publisher.terminate()
            if sampler is not None and sampler.is_alive():
                sampler.stop()
        finally:
            stuck = drained not in ("drained", "no estimate")
            code, stop_s, stdout = service.stop(min(args.stop_timeout, 30.0) if stuck else args.stop_timeout)
    put = np.asarray(pub.pop("line_put_s"))
    lat = detection_latencies(put, estimates)
    never = int(np.sum(np.isnan(lat)))
    # Past the warm-up: detections put after the first Estimate with any line detection in it arrived.
    first_line_estimate = next((t for t, n in estimates if n > 0), np.inf)
    steady = lat[(put > first_line_estimate) & ~np.isnan(lat)]
    lat = lat[~np.isnan(lat)]
    samples = sampler.samples
    t0 = pub["t_start"]
    # The warm-up lasts until the state the service bounds by design is full: the batch solver's line-frame
    # window (--batch-line-frames), full when an Estimate first has frames summarized. Growth before that is
    # the window filling (~410 simulated s into the hour run of session 14), not a leak.
    first_summary_sim = _sim_at(samples, first_summary[0])
    if sim_seconds and first_summary_sim is not None:
        warmup_sim_s = max(warmup_sim_s, first_summary_sim)
    status = status or {}
    received = status.get("received", {})
    # Not received = dropped on the way, or still in the service's queue (if it did not catch up).
    not_received = {t: pub["published"][t] - received.get(t, 0) for t in INPUT_TOPICS}
    in_queue = status.get("queue_depth") or 0
    # The per-frame figure where the service reports one; else one whole update (the full re-solve of old).
    update_source = next((k for k in ("frame_update_s", "update_s") if status.get(k)), "none reported")
    out.update({
        "publisher": pub,
        "estimates_received": len(estimates),
        "drained": drained == "drained", "drain_state": drained, "drain_s": t_drained - t_published,
        "update_source": update_source, "update_s": status.get(update_source),
        "update_cpu_s": status.get("frame_update_cpu_s"),  # the same folds' CPU time in the worker thread
        "worker_scheduling": status.get("worker_scheduling"),  # SCHED_FIFO or the normal scheduler (serve's flag)
        "service_updates": status.get("updates"),
        "service_publish_s": status.get("publish_s"), "service_batch_solve_s": status.get("batch_solve_s"),
        "service_batch_adopt_s": status.get("batch_adopt_s"),
        "service_worker": status.get("worker"),  # the worker's seconds by phase, its long passes
        "service_live_divergence": status.get("live_divergence"),  # the further passes the worker took
        "latency_s": percentiles(lat), "lines_never_in_an_estimate": never,
        # Each detection: [put - publisher start, latency] in s (NaN: never in an estimate), to see when it was slow.
        "latency_by_put": [[round(float(t - pub["t_start"]), 4), round(float(x), 5)]
                           for t, x in zip(put, detection_latencies(put, estimates))],
        "latency_after_first_line_estimate_s": percentiles(steady),
        "first_line_estimate_after_s": float(first_line_estimate - pub["t_start"])
        if np.isfinite(first_line_estimate) else None,
        "service_arrival_to_estimate_s": status.get("arrival_to_estimate_s"),
        "dropped": {"not_received_by_topic": not_received, "in_queue_at_end": in_queue,
                    "queue_full": status.get("dropped_queue_full"),
                    "total": sum(not_received.values()) - in_queue + (status.get("dropped_queue_full") or 0)},
        "rejected": status.get("rejected"),
        "cpu_pct_publishing": cpu_pct(samples, t0, t_published),
        "cpu_pct_until_drained": cpu_pct(samples, t0, t_drained),
        "cpu_pct_with_children_publishing": cpu_pct(samples, t0, t_published, col=5),
        "cpu_pct_with_children_until_drained": cpu_pct(samples, t0, t_drained, col=5),
        # The service's worker thread alone (validation, log, live fold, publish): the rest of the process is
        # Zenoh's delivery, the callbacks and the sender to the batch child.
        "cpu_pct_worker_thread_until_drained": (100.0 * status["worker_cpu_s"] / (t_drained - t0)
                                                if status.get("worker_cpu_s") is not None else None),
        "first_summary_sim_s": first_summary_sim,
        "memory": memory_figures(samples, t0, t_published, t_drained, warmup_sim_s=warmup_sim_s),
        "memory_with_children": memory_figures(samples, t0, t_published, t_drained, col=4, warmup_sim_s=warmup_sim_s),
        # (wall s since the first put, simulated s published, RSS MB, RSS MB with children)
        "rss_samples": [(round(w - t0, 3), round(sim, 3), round(r, 2), round(rt, 2)) for w, sim, r, _, rt, _ in samples],
        "status_final": status,
        "exit_code": code, "stop_s": stop_s, "service_stdout": stdout.strip().splitlines()[-3:],
        "service_stderr_tail": service.stderr_tail() if code != 0 or drained != "drained" else "",
    })
    return out


# --- report -----------------------------------------------------------------------------------


def _ms(d: dict | None, k: str) -> str:
    return "-" if not d or d.get(k) is None else f"{d[k] * 1e3:.1f}"


def _dropped(d: dict) -> str:
    by = {t: n for t, n in d["not_received_by_topic"].items() if n}
    more = f" (not received: {by}, {d['in_queue_at_end']} still queued)" if by else ""
    return f"{d['total']}{more}"


def _ready(status: dict) -> bool:
    """The batch child's kernels and the service's own loaded (a status without these fields: ready)."""
    return status.get("batch_solver_ready", True) and status.get("kernels_loaded", True)


def _mb(v) -> str:
    return "-" if v is None else f"{v:.0f}"


def checks(runs: list[dict], memory_run: dict | None) -> list[dict]:
    out = []
    for r in runs:
        s = r["speed"]
        upd = r["update_s"] or {}
        goal = GOALS["update_p99_s"]
        out.append({"check": f"{s:g}x: per-frame update p99 <= {goal * 1e3:g} ms ({r['update_source']})",
                    "value_s": upd.get("p99"), "pass": upd.get("p99") is not None and upd["p99"] <= goal})
        lat = r["latency_s"] or {}
        goal = GOALS["latency_p99_5x_s"] if s == 5 else GOALS["latency_p99_s"]
        out.append({"check": f"{s:g}x: detection-to-estimate latency p99 <= {goal * 1e3:g} ms, every detection included",
                    "value_s": lat.get("p99"), "never_included": r["lines_never_in_an_estimate"],
                    "pass": lat.get("p99") is not None and lat["p99"] <= goal
                    and r["lines_never_in_an_estimate"] == 0})
        if s == 1:
            out.append({"check": "1x: no message dropped", "value": r["dropped"]["total"],
                        "pass": r["dropped"]["total"] == 0})
        out.append({"check": f"{s:g}x: the service caught up once the publisher was done", "value": r["drain_state"],
                    "pass": r["drained"]})
        out.append({"check": f"{s:g}x: service exits 0 on SIGTERM", "value": r["exit_code"], "pass": r["exit_code"] == 0})
        lag = (r["publisher"]["lag_s"] or {}).get("p99")
        out.append({"check": f"{s:g}x: the publisher held its schedule (lag p99 < 5 ms; else the rate was not as asked)",
                    "value_s": lag, "pass": lag is not None and lag < 5e-3})
    if memory_run is not None:
        m = memory_run["memory"]
        hour = memory_run["publisher"]["sim_seconds"] >= 3600.0 - 1.0
        out.append({"check": "memory run: the service kept up to the end", "value": memory_run["drain_state"],
                    "stalled": memory_run["publisher"]["service_stalled"],
                    "pass": memory_run["drained"] and not memory_run["publisher"]["service_stalled"]})
        out.append({"check": "memory run: service exits 0 on SIGTERM", "value": memory_run["exit_code"],
                    "pass": memory_run["exit_code"] == 0})
        mc = memory_run["memory_with_children"]
        out.append({"check": f"memory: RSS growth of the service with its children after a "
                             f"{mc['warmup_sim_s']:.0f}-s simulated warm-up < 50 MB (median over the first and "
                             f"the last {mc['level_window_sim_s']:.0f} simulated s)"
                             + ("" if hour else " (less than a simulated hour was reached)"),
                    "value_mb": mc["growth_after_warmup_mb"], "growth_from_start_mb": mc["growth_mb"],
                    "slope_mb_per_sim_hour": mc["slope_mb_per_sim_hour"],
                    "main_process_growth_after_warmup_mb": m["growth_after_warmup_mb"],
                    "endpoints_mb": mc["growth_after_warmup_endpoints_mb"],
                    "pass": mc["growth_after_warmup_mb"] is not None
                    and mc["growth_after_warmup_mb"] < GOALS["memory_growth_mb_per_hour"] and hour})
    return out


def report(result: dict) -> str:
    lines = []
    log = result["meta"]["log"]
    lines.append(f"log: {log['duration_s']:.1f} s simulated, {log['counts']['joint_states']} joint states, "
                 f"{log['counts']['camera/line']} line detections (median {log['line_points_median']} points), "
                 f"{log['counts']['camera/target']} board views")
    runs = result["runs"] + ([result["memory_run"]] if result.get("memory_run") else [])
    if runs:
        lines.append("")
        lines.append("| speed | publisher lag p99 / max (ms) | update p50 / p99 / max (ms) | n updates | "
                     "latency p50 / p99 / max (ms) | past warm-up: p50 / p99 | never in an estimate | dropped | service CPU %, publishing / "
                     "until drained (with children); worker thread | RSS start / end / max (MB) | with children: start / end / max | "
                     "RSS slope (MB / sim h), alone / with children | drained | exit |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        lag, upd, lat, m = r["publisher"]["lag_s"], r["update_s"], r["latency_s"], r["memory"]
        warm = r["latency_after_first_line_estimate_s"]
        speed = f"{r['speed']:g}x" if isinstance(r["speed"], (int, float)) else "memory run"
        pct = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
        cpu = (f"{pct(r['cpu_pct_publishing'])} / {pct(r['cpu_pct_until_drained'])} "
               f"({pct(r['cpu_pct_with_children_publishing'])} / {pct(r['cpu_pct_with_children_until_drained'])}); "
               f"worker thread {pct(r.get('cpu_pct_worker_thread_until_drained'))}")
        mc = r["memory_with_children"]
        slope = " / ".join("-" if x["slope_mb_per_sim_hour"] is None else f"{x['slope_mb_per_sim_hour']:+.0f}"
                           for x in (m, mc))
        lines.append(f"| {speed} | {_ms(lag, 'p99')} / {_ms(lag, 'max')} | {_ms(upd, 'p50')} / {_ms(upd, 'p99')} / "
                     f"{_ms(upd, 'max')} ({r['update_source']}) | {(upd or {}).get('n', 0)} | {_ms(lat, 'p50')} / "
                     f"{_ms(lat, 'p99')} / {_ms(lat, 'max')} | {_ms(warm, 'p50')} / {_ms(warm, 'p99')} | "
                     f"{r['lines_never_in_an_estimate']} | "
                     f"{_dropped(r['dropped'])} | {cpu} | {_mb(m['start_mb'])} / "
                     f"{_mb(m['end_mb'])} / {_mb(m['max_mb'])} | {_mb(mc['start_mb'])} / {_mb(mc['end_mb'])} / "
                     f"{_mb(mc['max_mb'])} | {slope} | "
                     f"{'yes' if r['drained'] else 'NO: ' + r['drain_state']} ({r['drain_s']:.0f} s) | "
                     f"{'killed' if r['exit_code'] is None else r['exit_code']} |")
    for r in result["runs"]:
        w = r.get("service_worker")
        if w:  # what a frame that arrives during a long pass waits for
            busy = ", ".join(f"{k} {v:.2f}" for k, v in w["busy_s"].items())
            speed = f"{r['speed']:g}x" if isinstance(r["speed"], (int, float)) else "memory run"
            lines.append(f"{speed} worker: {w['passes']} passes, busy s: {busy}; passes over 5 / 10 / 20 ms: "
                         f"{' / '.join(str(n) for n in w['passes_over_ms'].values())} "
                         f"(over 5 ms, by the phase that took most: {w['passes_over_5_ms_by_phase']})")
        div = r.get("service_live_divergence")
        if div:
            lines.append(f"{speed} live estimate: further Gauss-Newton passes {div.get('live_relinearizations')}, "
                         f"batch solves started early / late {div.get('early_relinearizations')} / "
                         f"{div.get('late_relinearizations')}, largest divergence {div.get('max_sigma', 0):.2f} sigma")
        cpu = r.get("update_cpu_s")
        if cpu:  # the wall time beyond it is the machine's: the worker descheduled or waiting for the GIL
            lines.append(f"{speed} per-frame update, CPU time of the worker thread p50 / p99 / max (ms): "
                         f"{_ms(cpu, 'p50')} / {_ms(cpu, 'p99')} / {_ms(cpu, 'max')}; the worker under "
                         f"{r.get('worker_scheduling') or 'the normal scheduler'}")
    if result.get("memory_run"):
        mr = result["memory_run"]
        lines.append("")
        mc = mr["memory_with_children"]
        after = mc["growth_after_warmup_mb"]
        lines.append(f"memory run: {mr['publisher']['sim_seconds']:.0f} simulated s published in "
                     f"{mr['publisher']['wall_s']:.0f} s wall ({mr['publisher']['paused_for_service_s']:.0f} s "
                     f"paused for the service's queue{', then the service STALLED' if mr['publisher']['service_stalled'] else ''}); "
                     f"RSS with children {_mb(mc['start_mb'])} -> {_mb(mc['end_mb'])} MB, "
                     f"{'-' if after is None else f'{after:+.0f}'} MB after the {mc['warmup_sim_s']:.0f}-s warm-up")
    lines.append("")
    lines.append("update time: 'frame_update_s' is the service's per-frame figure; 'update_s' is one whole update "
                 "(a full re-solve in the service of commit 8ee4d1f), printed when the service does not report the "
                 "former. Latency: a line detection's put to the arrival here of the first Estimate that includes "
                 "it; 'past warm-up' counts only detections put after the first Estimate with any line in it.")
    lines.append("")
    lines.append("## Checks")
    for c in result["checks"]:
        v = c.get("value_s")
        vm = c.get("value_mb")
        val = (f"{v * 1e3:.2f} ms" if v is not None else f"{vm:+.1f} MB" if vm is not None
               else c.get("value", "-"))
        lines.append(f"- [{'PASS' if c['pass'] else 'FAIL'}] {c['check']}: {val}")
    return "\n".join(lines)


# --- main -------------------------------------------------------------------------------------


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--log", type=Path, help="MCAP log to replay (default: a simdata three-phase log)")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds of the generated log (about)")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--speeds", type=float, nargs="+", default=[1.0, 5.0], help="replay speeds (x real time)")
    p.add_argument("--robot", default="bench")
    p.add_argument("--prefix", default="eyesync")
    p.add_argument("--min-period", type=float, default=0.0,
                   help="eyesync serve --min-period (s); 0: an update whenever camera data arrived "
                        "(a 50 ms limit alone would break the 20 ms latency goal at 50 Hz)")
    p.add_argument("--service-arg", action="append", help="extra argument for eyesync serve (repeatable)")
    p.add_argument("--busy", type=int, default=0,
                   help="processes that each keep a core busy during every run (a machine doing other work)")
    p.add_argument("--service-repo", type=Path, default=REPO,
                   help="tree whose eyesync serve is measured (default: this one), e.g. a `git archive` of a commit")
    p.add_argument("--service-label", help="what --service-repo holds, for the JSON (e.g. 'git archive of abc123')")
    p.add_argument("--congestion", choices=["drop", "block"],
                   help="publishers' congestion control: drop (a robot that cannot wait; default of the speed runs) "
                        "or block (default of the memory run, which must not lose data)")
    p.add_argument("--drain-timeout", type=float, default=600.0, help="s to wait for the service to catch up")
    p.add_argument("--stop-timeout", type=float, default=300.0, help="s to wait for the service to exit on SIGTERM")
    p.add_argument("--stall-timeout", type=float, default=120.0,
                   help="s without the service taking anything from its queue before giving up on it")
    p.add_argument("--sample-period", type=float, default=1.0, help="s between RSS/CPU samples")
    p.add_argument("--memory-hour", action="store_true", help="instead: an hour of simulated data, RSS against it")
    p.add_argument("--memory-minutes", type=float, help="instead: N simulated minutes, RSS against them")
    p.add_argument("--memory-speed", type=float, default=0.0,
                   help="memory run's replay speed cap (x real time; 0: as fast as the service keeps up)")
    p.add_argument("--max-queue", type=int, default=5_000, help="memory run: pause while more published messages are not yet received")
    # At real time the batch solver is behind by at most a solve period's messages (a 15 000-frame window
    # solves in ~7 s; at duty 0.33 the next starts ~22 s later: ~23k messages at 1 kHz). 100k holds ~15 MB
    # more than that, a constant, and lets an hour run in ~15 min (30k: 34 min, the same growth).
    p.add_argument("--max-batch-backlog", type=int, default=100_000,
                   help="memory run: pause while more messages than this wait for the batch solver")
    p.add_argument("--json", type=Path, help=f"output (default {DEFAULT_JSON}, {DEFAULT_MEMORY_JSON} for the memory run)")
    p.add_argument("--workdir", type=Path, help="keep the generated log and service logs here (default: a temp dir)")
    # The publisher process (started by this script).
    p.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--speed", type=float, default=1.0, help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    p.add_argument("--sim-seconds", type=float, help=argparse.SUPPRESS)
    p.add_argument("--loop-start", type=float, help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _interrupt(*_):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.publisher:
        sys.exit(publisher_main(args))
    memory_s = 3600.0 if args.memory_hour else (args.memory_minutes * 60.0 if args.memory_minutes else None)
    args.congestion = args.congestion or ("block" if memory_s else "drop")
    git = git_describe()
    load_start = os.getloadavg()
    t_run = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="service_load-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        if args.log is not None:
            log_path, truth = args.log, read_truth(args.log)
        else:
            t0 = time.perf_counter()
            log_path, truth = make_log(workdir / "service_load.mcap", args.duration, args.seed)
            print(f"simulated the log in {time.perf_counter() - t0:.1f} s", flush=True)
        log_info = describe_log(log_path)
        runs, memory_run = [], None
        if memory_s is None:
            for k, speed in enumerate(args.speeds):
                print(f"{speed:g}x: replaying {log_info['duration_s']:.0f} s of data ...", flush=True)
                runs.append(run_once(args, log_path, speed, workdir / f"run{k}-{speed:g}x"))
        else:
            loop_start = truth["phases"]["line_following"][0] if truth and "phases" in truth else None
            print(f"memory run: {memory_s:.0f} simulated s ...", flush=True)
            memory_run = run_once(args, log_path, args.memory_speed, workdir / "memory", sim_seconds=memory_s,
                                  loop_start=loop_start, max_queue=args.max_queue)
    meta = {"command": command_line("service_load.py", argv),
            "date": dt_module.datetime.now(dt_module.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine(),
            "nproc": nproc(), "git": git, "runtime_s": time.perf_counter() - t_run,
            "load_average_start": load_start, "load_average_end": os.getloadavg(),
            "log": {**log_info, "generated": args.log is None, "seed": args.seed if args.log is None else None,
                    "path": str(args.log) if args.log else None},
            "service_repo": "." if args.service_repo == REPO else str(args.service_repo),
            "service_git": git if args.service_repo == REPO else git_describe(args.service_repo),
            "service_label": args.service_label,
            "min_period_s": args.min_period, "congestion": args.congestion, "busy_processes": args.busy, "goals": GOALS,
            "memory_run_sim_seconds": memory_s}
    result = {"meta": meta, "runs": runs, "memory_run": memory_run, "checks": checks(runs, memory_run)}
    out = args.json or Path(DEFAULT_MEMORY_JSON if memory_s else DEFAULT_JSON)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, result)
    print(report(result))
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _interrupt)  # so that the finally blocks stop the service and the publisher
    main()
