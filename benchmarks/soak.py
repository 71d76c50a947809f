"""Soak of the live service: an hour of 1 kHz joint states and 50 Hz line frames, hostile messages, kills.

Issue 15 asks for one hour of 1 kHz joint states and 50 Hz line frames with 1 % hostile messages mixed in,
the log child, the batch child and the publisher each killed once (``kill -9``) at random times, and at
the end: 0 crashes, every accepted message in the logs or counted as lost, and the final estimate equal
to ``eyesync solve`` of the logs.

- ``eyesync serve`` runs as a real child process on a free loopback port with a fresh log folder
  (``service_load.Service``). A simdata three-phase log (``service_load.make_log``) as long as the run
  (at most 20 minutes: an hour loops its line following, stamps and seq continued,
  ``service_load.message_stream``) is replayed at real time by a publisher process (this script with
  ``--publisher``).
- Hostile messages: each real message is followed or preceded, with probability ``--hostile-rate``
  (0.01), by one of: malformed JSON (the payload cut in half), wrong types (a string stamp, a dict of
  points), absurd values (a joint angle of -1e10 rad, a pixel at 1e10), out-of-range stamps (+1e6 s, and
  1e12 s), a duplicate of the message just sent, or (rarely: 8.5 MB each) an oversized payload. Those
  that carry a real message's seq and stamp are sent *before* it, so a refused one that still took its
  seq would cost the real message (it must not).
- Kills: at three random times within 10-85 % of the run (at least a tenth of the run apart, in random
  order), ``kill -9`` of the log child and of the batch child (their pids from ``status``) and of the
  publisher; the publisher is restarted 2 s later as a restarted bridge would be: the schedule goes on
  where the wall clock is (what it would have sent meanwhile is never sent) and its seq counts from 0
  again.
- At the end (publisher done, the service drained): the service is stopped with SIGTERM (exit 0 asked for)
  and its final Estimate caught; the logs are read back (``service.log.read_log``) and compared with the
  ``status`` counters: for each input topic, accepted messages not in a file must be at most
  ``log_errors``, and no file may hold a message that was not accepted. ``eyesync solve`` of each log file
  on its own (the service starts a new file every 10 minutes and after its log child died: each must
  solve), and ``eyesync solve --join`` of them all (the run as one log) is what the final Estimate is
  compared with, in the joined solve's sigmas (X translation per axis, dt, dz, da); and, for the record,
  one solve of all the records with the service's batch window (an ``Estimator`` with ``max_line_frames``).
  RSS of the service with its children is sampled every ``--sample-period`` s (``service_load.Sampler``).
- Crashes: the service process alive until SIGTERM and exiting 0, ``internal_errors`` empty, no
  ``Traceback`` on its stderr, ``children_lost`` empty, and each child restarted once after its kill.

    nice -n 10 python benchmarks/soak.py --minutes 10
    nice -n 10 python benchmarks/soak.py            # the issue's hour

Figures are printed and written to ``benchmarks/results/soak.json`` (``--json``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads only slow them down

import argparse
import datetime as dt_module
import itertools
import json
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MAX_UNIQUE_LOG_S = 1200.0  # s of simulated data at most; longer runs loop it (its noise then repeats)
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import zenoh  # noqa: E402

from provenance import command_line, git_describe, machine, nproc, write_json  # noqa: E402 (benchmarks/ is put on the path just above)
from service_load import Sampler, Service, _query_json, make_log, memory_figures, message_stream  # noqa: E402
from eyesync.service.log import read_log  # noqa: E402
from eyesync.service.messages import MAX_PAYLOAD_BYTES  # noqa: E402
from eyesync.service.zenoh_io import INPUT_TOPICS, ZenohOptions, key  # noqa: E402

DEFAULT_JSON = "benchmarks/results/soak.json"
# Hostile kinds and their weights among hostile messages (oversized ones are 8.5 MB: rare).
HOSTILE = {"malformed_json": 0.2, "wrong_types": 0.2, "absurd_values": 0.2, "out_of_range_stamp": 0.2,
           "duplicate": 0.19, "oversized": 0.01}
OVERSIZED = b'{"stamp": 1.0, "seq": 1, "pad": "' + b"x" * (MAX_PAYLOAD_BYTES + 512 * 1024) + b'"}'
COMPARED = ("time_offset", "scale_error", "rotation_error")


# --- the publisher process --------------------------------------------------------------------


def hostile(kind: str, topic: str, payload: bytes, rng: random.Random) -> tuple[bytes, bool]:
    """A hostile payload of ``kind`` made from the real message ``payload``; True if it goes before the real one."""
    if kind == "malformed_json":
        return payload[: len(payload) // 2], False
    if kind == "oversized":
        return OVERSIZED, False
    if kind == "duplicate":
        return payload, False
    out = json.loads(payload)
    if kind == "wrong_types":
        if rng.random() < 0.5:
            out["stamp"] = "now"
        elif topic == "joint_states":
            out["position"] = "all of them"
        else:
            out["points"] = {"x": 1}
        return json.dumps(out).encode(), True
    if kind == "absurd_values":
        if topic == "joint_states":
            q = list(out["position"])
            q[rng.randrange(len(q))] = -1e10 if rng.random() < 0.5 else 1e308
            out["position"] = q
        elif topic == "camera/line":
            pts = [list(p) for p in out["points"]]
            pts[rng.randrange(len(pts))] = [1e10, -1e10]
            out["points"] = pts
        else:
            return payload[: len(payload) // 2], False
        return json.dumps(out).encode(), True
    if kind == "out_of_range_stamp":
        out["stamp"] = out["stamp"] + 1e6 if rng.random() < 0.5 else 1e12
        return json.dumps(out).encode(), True
    raise ValueError(kind)


def publisher_main(args) -> int:
    """``--publisher``: put the stream at real time from ``--origin`` (wall s of t_rel 0), hostile ones mixed in.

    Messages whose time is already past at the start are skipped (a restarted bridge sends what is now);
    with ``--seq-reset`` every topic's seq counts from 0 again. Counts go to ``--counts`` every second.
    """
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rng = random.Random(args.seed)
    kinds, weights = list(HOSTILE), list(HOSTILE.values())
    records = sorted(read_log(args.log), key=lambda r: r.log_time_ns)
    setup = next(r.data for r in records if r.topic == "setup")
    published = {t: 0 for t in INPUT_TOPICS}
    sent_hostile = {k: 0 for k in HOSTILE}
    seq0: dict[str, int] = {}
    skipped = 0
    counts_path = Path(args.counts)

    def write_counts(t_rel: float, done: bool) -> None:
        tmp = counts_path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"published": published, "hostile": sent_hostile, "sim_t": t_rel,
                                   "skipped_at_start": skipped, "done": done}))
        tmp.replace(counts_path)

    with zenoh.open(ZenohOptions(connect=[args.connect]).config()) as session:
        pubs = {t: session.declare_publisher(key(args.prefix, args.robot, t),
                                             congestion_control=zenoh.CongestionControl.DROP) for t in INPUT_TOPICS}
        t_wait = time.time()
        while not all(p.matching_status.matching for p in pubs.values()):
            if time.time() - t_wait > 30.0 or stop.is_set():
                print("error: the service's subscribers did not appear within 30 s", flush=True)
                return 2
            time.sleep(0.02)
        stream = message_stream(records, args.sim_seconds, args.loop_start)
        first = next(stream, None)  # a long log is parsed before its first message: seconds, not on the clock
        origin = args.origin if args.origin is not None else time.time() + 0.2
        print(f"start {origin:.6f}", flush=True)
        pubs["setup"].put(setup)  # first, also after a restart (the same Setup again is harmless)
        published["setup"] += 1
        next_counts, t_rel = time.time() + 1.0, 0.0
        for topic, t_rel, payload in itertools.chain([first] if first is not None else [], stream):
            if stop.is_set():
                break
            if topic == "setup":
                continue
            target = origin + t_rel
            wait = target - time.time()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.5 and published["joint_states"] == 0:
                skipped += 1  # before this process started: never sent
                continue
            if args.seq_reset:
                d = json.loads(payload)
                d["seq"] -= seq0.setdefault(topic, d["seq"])
                payload = json.dumps(d).encode()
            bad = None
            if rng.random() < args.hostile_rate:
                kind = rng.choices(kinds, weights)[0]
                bad, before = hostile(kind, topic, payload, rng)
                sent_hostile[kind] += 1
                if before:
                    pubs[topic].put(bad)
                    bad = None
            pubs[topic].put(payload)
            published[topic] += 1
            if bad is not None:
                pubs[topic].put(bad)
            if time.time() >= next_counts:
                write_counts(t_rel, False)
                next_counts += 1.0
        write_counts(t_rel, not stop.is_set())
        for p in pubs.values():
            p.undeclare()
    print("done", flush=True)
    return 0


class Publisher:
    """This script with ``--publisher``; ``sim_progress`` (simulated s published) for ``Sampler``."""

    def __init__(self, args, log_path: Path, endpoint: str, counts: Path, *, origin: float | None,
                 seq_reset: bool, seed: int, loop_start: float | None):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--publisher", "--log", str(log_path),
               "--connect", endpoint, "--robot", args.robot, "--prefix", args.prefix, "--counts", str(counts),
               "--sim-seconds", f"{args.minutes * 60.0:g}", "--hostile-rate", f"{args.hostile_rate:g}",
               "--seed", str(seed)]
        if origin is not None:
            cmd += ["--origin", repr(origin)]
        if seq_reset:
            cmd += ["--seq-reset"]
        if loop_start is not None:
            cmd += ["--loop-start", repr(loop_start)]
        self.counts = counts
        self.origin: float | None = None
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
                self.origin = float(parts[1])
                self.started.set()
            else:
                self.lines.append(line.rstrip())
        self.started.set()

    def read_counts(self) -> dict | None:
        try:
            return json.loads(self.counts.read_text())
        except (OSError, json.JSONDecodeError):
            return None


class Progress:
    """Simulated seconds published, for ``Sampler``: wall time since the first publisher's origin."""

    def __init__(self):
        self.origin: float | None = None

    @property
    def sim_progress(self) -> float:
        return 0.0 if self.origin is None else max(time.time() - self.origin, 0.0)


# --- checks -----------------------------------------------------------------------------------


def logged_messages(log_dir: Path) -> tuple[dict, list[str], int]:
    """Per input topic, the set of payloads in every log file of ``log_dir``; the files; corrupt-file count."""
    out = {t: set() for t in INPUT_TOPICS}
    files = sorted(str(p) for p in log_dir.glob("*.mcap"))
    bad = 0
    for p in files:
        try:
            for rec in read_log(Path(p)):
                if rec.topic in out:
                    out[rec.topic].add(rec.data)
        except Exception as err:  # noqa: BLE001 (reported: a file the service wrote that cannot be read)
            print(f"cannot read {p}: {err}", flush=True)
            bad += 1
    return out, files, bad


def sigma_distances(a: dict, b: dict) -> dict:
    """|a - b| in b's sigmas: X translation per axis, dt, dz, da (where both determined)."""
    out = {}
    if a.get("T_flange_camera") is not None and b.get("T_flange_camera") is not None and b.get("hand_eye_sigma"):
        ta, tb = np.asarray(a["T_flange_camera"])[:3, 3], np.asarray(b["T_flange_camera"])[:3, 3]
        s = np.asarray(b["hand_eye_sigma"]["trans"])
        for axis, d in zip("xyz", np.abs(ta - tb) / s):
            out[f"X_t{axis}"] = float(d)
    for name in COMPARED:
        x, y = a.get(name) or {}, b.get(name) or {}
        if x.get("value") is not None and y.get("value") is not None and y.get("sigma"):
            out[name] = abs(x["value"] - y["value"]) / y["sigma"]
    return out


def _eyesync_solve(log_dir: Path, out_dir: Path, timeout: float, *options: str):
    """``eyesync solve OPTIONS --out OUT_DIR`` of every log file of ``log_dir``, as a process: ``(the files,
    the finished process or None when it ran past timeout, seconds)``."""
    files = sorted(str(p) for p in log_dir.glob("*.mcap"))
    t0 = time.time()
    try:
        proc = subprocess.run([sys.executable, "-m", "eyesync.clients.cli", "solve", "--quiet", *options,
                               "--out", str(out_dir), *files], cwd=REPO, capture_output=True, text=True,
                              timeout=timeout, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    except subprocess.TimeoutExpired:
        proc = None
    return files, proc, time.time() - t0


def solve_logs(log_dir: Path, out_dir: Path, timeout: float) -> dict:
    """``eyesync solve`` of every log file of ``log_dir`` (it solves each file on its own): seconds, how many
    Estimates it wrote, its exit status and stderr tail."""
    files, proc, seconds = _eyesync_solve(log_dir, out_dir, timeout, "--jobs", "1")
    if proc is None:
        return {"seconds": seconds, "exit": None, "estimates": 0, "files": len(files), "stderr_tail": "timed out"}
    return {"seconds": seconds, "exit": proc.returncode, "files": len(files),
            "estimates": len(list(out_dir.glob("*.json"))), "stderr_tail": (proc.stderr or "")[-2000:],
            "last_file_estimate": _load(out_dir / (Path(files[-1]).stem + ".json")) if files else None}


def solve_logs_joined(log_dir: Path, out_dir: Path, timeout: float) -> tuple[dict | None, float, str | None]:
    """``eyesync solve --join`` of every log file of ``log_dir``: the run's files as one log (its Estimate,
    seconds, and why there is none)."""
    _, proc, seconds = _eyesync_solve(log_dir, out_dir, timeout, "--join", "joined")
    if proc is None:
        return None, seconds, f"not finished in {timeout:g} s"
    got = _load(out_dir / "joined.json")
    if proc.returncode != 0 or got is None:
        return None, seconds, f"exit {proc.returncode}: {proc.stderr[-500:]}"
    return got, seconds, None


def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def solve_joined(log_dir: Path, max_line_frames: int | None) -> tuple[dict | None, float, str | None]:
    """The batch answer of every log file of ``log_dir`` together: an ``Estimator`` fed all their records in
    log-time order, as ``eyesync solve`` feeds it one file (``service.batch.estimator_from_log``); copies of
    a record in two files (re-sent after a log child died) are dropped as duplicates by the Estimator."""
    import dataclasses

    from eyesync.factors.errors import EyesyncError
    from eyesync.service.estimator import Estimator, EstimatorConfig

    t0 = time.time()
    cfg = dataclasses.replace(EstimatorConfig(), max_line_frames=max_line_frames)
    est = Estimator(cfg)
    recs = [r for p in sorted(log_dir.glob("*.mcap")) for r in read_log(p)]
    recs.sort(key=lambda r: r.log_time_ns)
    for r in recs:
        if r.topic in INPUT_TOPICS:
            est.add(r.topic, r.data)
    del recs
    try:
        return est.solve(), time.time() - t0, None
    except EyesyncError as err:
        return None, time.time() - t0, str(err)


def solve_joined_process(log_dir: Path, max_line_frames: int | None, out: Path,
                         timeout: float) -> tuple[dict | None, float, str | None]:
    """``solve_joined`` in a process of its own (this script with ``--joined-solve``), given up after ``timeout`` s."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--joined-solve", str(log_dir), "--out", str(out)]
    if max_line_frames is not None:
        cmd += ["--window", str(max_line_frames)]
    t0 = time.time()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                              env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    except subprocess.TimeoutExpired:
        return None, time.time() - t0, f"not finished in {timeout:g} s"
    got = _load(out)
    if proc.returncode != 0 or got is None:
        return None, time.time() - t0, f"exit {proc.returncode}: {proc.stderr[-500:]}"
    return got.get("estimate"), got["seconds"], got.get("error")


# --- the run ----------------------------------------------------------------------------------


def kill(pid: int | None) -> bool:
    if not pid:
        return False
    try:
        os.kill(pid, signal.SIGKILL)
        return True
    except ProcessLookupError:
        return False


def run(args, workdir: Path) -> dict:
    duration = args.minutes * 60.0
    rng = random.Random(args.seed)
    t0 = time.perf_counter()
    # A looped log repeats its noise: each lap's errors are the same, so the solves' errors do not average
    # down while their sigmas shrink, and (measured on a 60-s log looped for 10 minutes) the batch solve's dt
    # depended by 15 of its sigmas on the coarse stage's subsample, which a log without repeats does not show
    # (0.1 sigma). So the run's own length of data is simulated, up to MAX_UNIQUE_LOG_S (~50 s and 0.7 GB
    # for 10 minutes).
    log_seconds = args.log_seconds if args.log_seconds is not None else min(60.0 * args.minutes + 15.0, MAX_UNIQUE_LOG_S)
    log_path, truth = make_log(workdir / "soak.mcap", log_seconds, args.seed)
    print(f"simulated the log in {time.perf_counter() - t0:.1f} s", flush=True)
    loop_start = truth["phases"]["line_following"][0] if truth and "phases" in truth else None
    # Three kill times within 10-85 % of the run, at least a tenth of the run apart, in random order.
    while True:
        times = sorted(rng.uniform(0.10, 0.85) * duration for _ in range(3))
        if min(np.diff(times)) >= 0.1 * duration:
            break
    victims = ["log", "batch", "publisher"]
    rng.shuffle(victims)
    plan = sorted(zip(times, victims))
    print("kill plan (s after start): " + ", ".join(f"{v} at {t:.0f}" for t, v in plan), flush=True)

    service = Service(args.robot, args.prefix, workdir, args.min_period, args.service_arg or [])
    alive_key, status_key = (key(args.prefix, args.robot, t) for t in ("alive", "status"))
    estimates: list[tuple[float, dict]] = []
    lock = threading.Lock()

    def on_estimate(sample) -> None:
        try:
            e = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with lock:
            estimates[:] = [(time.time(), e)]  # the latest only: an hour of them is memory of this script

    progress = Progress()
    sampler = Sampler(service.pid, args.sample_period, progress)
    out: dict = {"service_cmd": ["python"] + service.cmd[1:], "kill_plan": [{"t_s": t, "victim": v} for t, v in plan],
                 "kills": []}
    publishers: list[Publisher] = []
    hostile_total = {k: 0 for k in HOSTILE}
    published_total = {t: 0 for t in INPUT_TOPICS}
    final = status = None
    code = stop_s = None
    stdout = ""
    try:
        with zenoh.open(ZenohOptions(connect=[service.endpoint]).config()) as session:
            session.declare_subscriber(key(args.prefix, args.robot, "estimate"), on_estimate)
            out["service_start_s"] = service.wait_alive(session, alive_key)
            pub = Publisher(args, log_path, service.endpoint, workdir / "counts0.json", origin=None, seq_reset=False,
                            seed=args.seed + 1, loop_start=loop_start)
            publishers.append(pub)
            if not pub.started.wait(120.0) or pub.origin is None:
                raise RuntimeError(f"publisher did not start: {' | '.join(pub.lines[-5:])}")
            origin = progress.origin = pub.origin
            sampler.sample()
            sampler.start()
            pending = list(plan)
            next_print = time.time() + 60.0
            while True:
                now = time.time() - origin
                if pending and now >= pending[0][0]:
                    _, victim = pending.pop(0)
                    st = _query_json(session, status_key, 30.0) or {}
                    if victim == "publisher":
                        pid = publishers[-1].proc.pid
                        ok = kill(pid)
                        publishers[-1].proc.wait()
                        time.sleep(2.0)
                        publishers.append(Publisher(args, log_path, service.endpoint,
                                                    workdir / f"counts{len(publishers)}.json", origin=origin,
                                                    seq_reset=True, seed=args.seed + 1 + len(publishers),
                                                    loop_start=loop_start))
                    else:
                        pid = st.get("log_pid" if victim == "log" else "batch_solver_pid")
                        ok = kill(pid)
                    out["kills"].append({"victim": victim, "pid": pid, "t_s": round(now, 1), "killed": ok})
                    print(f"{now:.0f} s: kill -9 {victim} (pid {pid}): {'done' if ok else 'NOT FOUND'}", flush=True)
                if publishers[-1].proc.poll() is not None and not pending:
                    break
                if publishers[-1].proc.poll() is not None and pending and pending[0][1] != "publisher":
                    break  # the publisher finished before the last kill (can only happen when it fell behind)
                if service.proc.poll() is not None:
                    raise RuntimeError(f"eyesync serve exited with {service.proc.returncode}: {service.stderr_tail()}")
                if time.time() >= next_print:
                    st = _query_json(session, status_key, 30.0) or {}
                    s = sampler.samples[-1] if sampler.samples else None
                    print(f"{now:.0f} s: received {sum(st.get('received', {}).values())}, accepted "
                          f"{st.get('accepted', {}).get('camera/line')} lines, backlog {st.get('batch_backlog')}, "
                          f"RSS with children {s[4] if s else float('nan'):.0f} MB", flush=True)
                    next_print += 60.0
                time.sleep(0.2)
            t_published = time.time()
            out["publisher_exit_codes"] = [p.proc.wait() for p in publishers]
            for p in publishers:
                c = p.read_counts() or {"published": {}, "hostile": {}}
                for t, n in c["published"].items():
                    published_total[t] += n
                for k, n in c["hostile"].items():
                    hostile_total[k] += n
            # Drained: nothing queued, nothing more arriving, the batch solver caught up, the log flushed.
            last, t_drain = None, time.time()
            while time.time() - t_drain < args.drain_timeout:
                status = _query_json(session, status_key, 30.0)
                if status is not None:
                    now_state = (sum(status["received"].values()), status["batch_backlog"],
                                 status["pending_bytes"]["log"])
                    if status["queue_depth"] == 0 and now_state == last and now_state[1] == 0 and now_state[2] == 0:
                        break
                    last = now_state
                time.sleep(2.0)
            out["drain_s"] = time.time() - t_drain
            out["status_before_stop"] = status
            sampler.sample()
            sampler.stop()
            t_stop = time.time()
            code, stop_s, stdout = service.stop(args.stop_timeout)
            time.sleep(1.0)
            with lock:
                # The final Estimate: one published after SIGTERM when the service had anything new for it
                # (a last batch solve), else the last one before (its last batch solve had everything).
                final_at, final = estimates[-1] if estimates else (None, None)
            out["final_after_sigterm"] = final_at is not None and final_at >= t_stop
    finally:
        for p in publishers:
            if p.proc.poll() is None:
                p.proc.kill()
        if service.proc.poll() is None:
            service.stop(30.0)
    stderr = service.stderr_tail(200_000)
    out.update({"exit_code": code, "stop_s": stop_s, "stdout_tail": stdout[-2000:],
                "stderr_tracebacks": stderr.count("Traceback"), "stderr_tail": stderr[-3000:],
                "published_counted": published_total, "hostile_sent_counted": hostile_total,
                "final_estimate_caught": final is not None})
    # Memory: RSS of the service with its children, and alone.
    warm = min(300.0, 0.25 * duration)
    out["memory_with_children"] = memory_figures(sampler.samples, sampler.samples[0][0], t_published,
                                                 sampler.samples[-1][0], col=4, warmup_sim_s=warm)
    out["memory"] = memory_figures(sampler.samples, sampler.samples[0][0], t_published, sampler.samples[-1][0],
                                   col=2, warmup_sim_s=warm)
    out["rss_samples"] = [(round(s[1], 1), round(s[2], 1), round(s[4], 1)) for s in sampler.samples[:: max(
        1, len(sampler.samples) // 240)]]
    # Accounting: what the status says was accepted, against the files.
    logged, files, bad_files = logged_messages(service.log_dir)
    accepted = status["accepted"] if status else {}
    missing = {t: accepted.get(t, 0) - len(logged[t]) for t in INPUT_TOPICS if t != "setup"}
    out["accounting"] = {"accepted": accepted, "logged_unique": {t: len(v) for t, v in logged.items()},
                         "accepted_not_in_logs": missing, "log_errors": status.get("log_errors") if status else None,
                         "log_files": len(files), "unreadable_files": bad_files,
                         "rejected": status.get("rejected") if status else None,
                         "received": status.get("received") if status else None}
    # eyesync solve of the logs (per file), and the batch answer of all of them together, against the final.
    joined = {}
    for label, window in (("service_window", args.batch_line_frames), ("unwindowed", None)):
        if window is None:  # what a user runs: eyesync solve --join of the log folder's files
            est, secs, err = solve_logs_joined(service.log_dir, workdir / "joined", args.solve_timeout)
        else:  # one solve of everything with the service's window (summaries made after it, so none here)
            est, secs, err = solve_joined_process(service.log_dir, window, workdir / f"joined-{label}.json",
                                                  args.solve_timeout)
        joined[label] = {"seconds": secs, "error": err,
                         "final_vs_this_sigma": sigma_distances(final, est) if final and est else None}
        print(f"joined batch solve ({label}): {secs:.0f} s, final vs it (its sigmas): "
              f"{joined[label]['final_vs_this_sigma'] or err}", flush=True)
    out["joined_solve"] = joined
    out["eyesync_solve"] = solve_logs(service.log_dir, workdir / "solved", args.solve_timeout)
    out["final_vs_solve_sigma"] = joined["unwindowed"]["final_vs_this_sigma"]
    out["final_estimate"] = {k: final.get(k) for k in ("T_flange_camera", "hand_eye_sigma", *COMPARED, "stats")} \
        if final else None
    out["truth"] = {k: truth.get(k) for k in ("T_flange_camera", *COMPARED)} if truth else None
    if final and truth:
        out["final_vs_truth_sigma"] = sigma_distances({"T_flange_camera": truth["T_flange_camera"],
                                                       **{k: {"value": truth[k]} for k in COMPARED if k in truth}},
                                                      final)
    return out


def checks(r: dict) -> list[dict]:
    st = r.get("status_before_stop") or {}
    acc = r["accounting"]
    missing = sum(max(v, 0) for v in acc["accepted_not_in_logs"].values())
    extra = sum(max(-v, 0) for v in acc["accepted_not_in_logs"].values())
    restarts = {"log": st.get("log_restarts"), "batch": st.get("batch_restarts")}
    d = r.get("final_vs_solve_sigma")
    dw = r["joined_solve"]["service_window"]["final_vs_this_sigma"]
    return [
        {"check": "0 service crashes: exit 0 on SIGTERM, no traceback, no internal error, no child lost",
         "value": {"exit": r["exit_code"], "tracebacks": r["stderr_tracebacks"],
                   "internal_errors": st.get("internal_errors"), "children_lost": st.get("children_lost")},
         "pass": r["exit_code"] == 0 and r["stderr_tracebacks"] == 0 and not st.get("internal_errors")
         and not st.get("children_lost")},
        {"check": "each of log child, batch child, publisher killed once, and the children restarted",
         "value": {"kills": [(k["victim"], k["killed"]) for k in r["kills"]], "restarts": restarts},
         "pass": len(r["kills"]) == 3 and all(k["killed"] for k in r["kills"])
         and restarts["log"] == 1 and restarts["batch"] == 1},
        {"check": "every accepted message in the logs or counted lost (missing <= log_errors, none extra, "
                  "every file readable)",
         "value": {"missing": missing, "log_errors": acc["log_errors"], "extra": extra,
                   "unreadable_files": acc["unreadable_files"]},
         "pass": acc["log_errors"] is not None and missing <= acc["log_errors"] and extra == 0
         and acc["unreadable_files"] == 0},
        {"check": "eyesync solve of the log files: exit 0, an Estimate for each file",
         "value": {k: r["eyesync_solve"][k] for k in ("exit", "files", "estimates")},
         "pass": r["eyesync_solve"]["exit"] == 0 and r["eyesync_solve"]["estimates"] == r["eyesync_solve"]["files"]},
        {"check": "final estimate = eyesync solve --join of the log files within 1 sigma (each of X, dt, dz, da)",
         "value": d, "pass": bool(d) and len(d) == 6 and max(d.values()) <= 1.0},
        {"check": "final estimate = batch solve of all the logs with the service's batch window, within 1 sigma",
         "value": dw, "pass": bool(dw) and len(dw) == 6 and max(dw.values()) <= 1.0},
    ]


def report(result: dict) -> str:
    r = result["run"]
    lines = [f"soak: {result['meta']['minutes']:g} min, kills {[(k['victim'], k['t_s']) for k in r['kills']]}",
             f"published (counted by the publishers; a killed one's last second is not): {r['published_counted']}",
             f"hostile sent: {r['hostile_sent_counted']}",
             f"status: received {r['accounting']['received']}, accepted {r['accounting']['accepted']}",
             f"rejected: {r['accounting']['rejected']}",
             f"logs: {r['accounting']['log_files']} files, unique {r['accounting']['logged_unique']}, "
             f"accepted not in logs {r['accounting']['accepted_not_in_logs']}, log_errors {r['accounting']['log_errors']}",
             f"eyesync solve of the {r['eyesync_solve']['files']} files (each alone): exit {r['eyesync_solve']['exit']}, "
             f"{r['eyesync_solve']['estimates']} Estimates, {r['eyesync_solve']['seconds']:.0f} s",
             f"joined batch solve of all files: {r['joined_solve']}",
             f"final vs truth (final's sigma): {r.get('final_vs_truth_sigma')}"]
    for name in ("memory_with_children", "memory"):
        m = r[name]
        g = m.get("growth_after_warmup_mb")
        lines.append(f"RSS {name.replace('_', ' ')}: start {m['start_mb']:.0f} MB, end {m['end_mb']:.0f}, max "
                     f"{m['max_mb']:.0f}; growth after the {m.get('warmup_sim_s', 0):.0f}-s warm-up "
                     f"{'-' if g is None else f'{g:+.1f}'} MB (medians of first/last "
                     f"{m.get('level_window_sim_s', 0):.0f} s)")
    lines.append("")
    for c in result["checks"]:
        lines.append(f"- [{'PASS' if c['pass'] else 'FAIL'}] {c['check']}: {c['value']}")
    return "\n".join(lines)


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=60.0, help="length of the soak (default: the issue's hour)")
    p.add_argument("--hostile-rate", type=float, default=0.01, help="hostile messages per real message")
    p.add_argument("--seed", type=int, default=15)
    p.add_argument("--log-seconds", type=float, default=None,
                   help="simulated seconds of the log, looped when the run is longer (default: the run's length, "
                        f"at most {MAX_UNIQUE_LOG_S:g} s)")
    p.add_argument("--robot", default="soak")
    p.add_argument("--prefix", default="eyesync")
    p.add_argument("--min-period", type=float, default=0.05, help="eyesync serve --min-period (s)")
    p.add_argument("--service-arg", action="append", help="extra argument for eyesync serve (repeatable)")
    p.add_argument("--sample-period", type=float, default=5.0, help="s between RSS samples")
    p.add_argument("--drain-timeout", type=float, default=600.0)
    p.add_argument("--stop-timeout", type=float, default=600.0)
    p.add_argument("--solve-timeout", type=float, default=1800.0)
    p.add_argument("--batch-line-frames", type=int, default=15_000,
                   help="the service's batch window (ServiceConfig.batch_line_frames), for the second joined solve")
    p.add_argument("--label", help="what tree was measured, for the JSON (e.g. 'git archive of abc123')")
    p.add_argument("--json", type=Path, default=Path(DEFAULT_JSON))
    p.add_argument("--workdir", type=Path, help="keep the log, the service's logs and counts here")
    p.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--joined-solve", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--window", type=int, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--log", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--counts", help=argparse.SUPPRESS)
    p.add_argument("--origin", type=float, help=argparse.SUPPRESS)
    p.add_argument("--seq-reset", action="store_true", help=argparse.SUPPRESS)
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
    if args.joined_solve is not None:
        est, secs, err = solve_joined(args.joined_solve, args.window)
        args.out.write_text(json.dumps({"estimate": est, "seconds": secs, "error": err}))
        sys.exit(0)
    t_run = time.perf_counter()
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        workdir = args.workdir or Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        r = run(args, workdir)
    meta = {"command": command_line("soak.py", argv),
            "date": dt_module.datetime.now(dt_module.timezone.utc).isoformat(timespec="seconds"),
            "machine": machine(), "nproc": nproc(), "git": git_describe(), "runtime_s": time.perf_counter() - t_run,
            "load_average_start": load_start, "load_average_end": os.getloadavg(), "minutes": args.minutes,
            "hostile_rate": args.hostile_rate, "seed": args.seed, "label": args.label}
    result = {"meta": meta, "run": r}
    result["checks"] = checks(r)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, result, default=str)
    print(report(result))
    print(f"\nwrote {args.json}")
    return result


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _interrupt)
    main()
