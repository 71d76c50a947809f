"""The live estimate against the batch answer of the same data, over N plain 1x runs of an example log.

Issue 15: "over 20 plain 1x runs of three_phases.mcap the live estimate never more than 3 sigma from the
batch answer of the same data at any published moment". The approach of ``tests/test_live_watch.py``:
each run replays the log at real time (``--speed``) into a fresh ``EyesyncService`` over loopback Zenoh
(publishers with congestion control BLOCK), records every published Estimate with its arrival time, then
compares ``--checked`` of those with lines (evenly spread) with ``Estimator`` (as ``eyesync solve`` runs
it) on the messages the service had logged when it published them: |live - batch| in the batch's sigmas
for X's translation (per axis), dt, dz, da where both report them. The batch the live estimate was
anchored on (the first ``stats.live.batch_messages`` of the log) is compared with it too: where that
anchor batch is itself more than 3 sigma from the batch of the same data, the batch answer jumped
between nearby prefixes, which no linear fold follows ("unstable" below).

The batch of the logged messages leaves out the line frames stamped within 0.1 s (2 dt prior sigmas) of its
last joint state, which the live estimate has folded ~21 ms after their exposure: in the first frames of a
test motion each frame shrinks dt's sigma several times, so those ~4 frames alone put the two many sigmas
apart. Each row therefore also gives ``sigma_same_frames``: the live estimate against the batch of the same
messages plus the joint states logged after them up to 0.1 s past their newest line frame (the same frames,
none left out; no new camera data). The goal's figure stays the first.

    python benchmarks/live_vs_batch.py --runs 20
    python benchmarks/live_vs_batch.py --runs 3 --checked 8

Each run takes the log's length in real time plus ``--checked`` x 2 batch solves. Results go to
``benchmarks/results/live_vs_batch.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import datetime as dt_module
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import zenoh  # noqa: E402

from provenance import command_line, git_describe, machine, nproc, write_json  # noqa: E402
from service_load import free_port  # noqa: E402
from soak import sigma_distances  # noqa: E402
from eyesync.factors.errors import EyesyncError  # noqa: E402
from eyesync.service.estimator import Estimator  # noqa: E402
from eyesync.service.log import read_log  # noqa: E402
from eyesync.service.messages import parse  # noqa: E402
from eyesync.service.server import EyesyncService, ServiceConfig  # noqa: E402
from eyesync.service.zenoh_io import ZenohOptions, key  # noqa: E402

EXAMPLE = REPO.parent / "shared" / "examples" / "three_phases.mcap"
DEFAULT_JSON = "benchmarks/results/live_vs_batch.json"
ROBOT = "lvb"
GOAL_SIGMA = 3.0


def replay(endpoint: str, records, speed: float) -> None:
    """Put ``(topic, t_rel_s, payload)`` at ``t_rel_s / speed`` after the start (BLOCK: nothing dropped)."""
    with zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        pubs = {t: s.declare_publisher(key("eyesync", ROBOT, t), congestion_control=zenoh.CongestionControl.BLOCK)
                for t in {r[0] for r in records}}
        start = time.monotonic() + 0.2
        for topic, t_rel, payload in records:
            wait = start + t_rel / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[topic].put(payload)


def batch(records) -> dict | None:
    est = Estimator()
    for r in records:
        est.add(r.topic, r.data)
    try:
        return est.solve()
    except EyesyncError:
        return None


def with_joints_for_frames(records, later, margin_s: float = 0.1 + 0.01):
    """``records`` plus the joint states of ``later`` stamped up to ``margin_s`` past the newest line frame of
    ``records``: the batch of the same frames (it skips frames within 0.1 s of its last joint state)."""
    lines = [parse(r.topic, r.data).stamp for r in records if r.topic == "camera/line"]
    if not lines:
        return list(records)
    until = max(lines) + margin_s
    return list(records) + [r for r in later if r.topic == "joint_states" and parse(r.topic, r.data).stamp <= until]


def wait_for(cond, timeout: float) -> bool:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.05)
    return False


def one_run(records, speed: float, n_checked: int, workdir: Path) -> dict:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    published: list[tuple[int, dict]] = []
    lock = threading.Lock()

    def on_estimate(sample):
        with lock:
            published.append((time.time_ns(), json.loads(sample.payload.to_bytes())))

    n_lines = sum(1 for r in records if r[0] == "camera/line")
    cfg = ServiceConfig(robot=ROBOT, zenoh=ZenohOptions(listen=[endpoint]), log_dir=workdir)
    t0 = time.time()
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        s.declare_subscriber(key("eyesync", ROBOT, "estimate"), on_estimate)
        time.sleep(0.3)
        replay(endpoint, records, speed)
        drained = wait_for(lambda: service.status()["accepted"]["camera/line"] == n_lines and service._queue.empty(),
                           120.0)
        time.sleep(1.0)
        status = service.status()
    replay_s = time.time() - t0
    logged = [r for p in sorted(workdir.glob(f"{ROBOT}-*.mcap")) for r in read_log(p)]
    with lock:
        with_lines = [(t, e) for t, e in published if e["stats"].get("line_detections", 0) > 0]
    idx = np.unique(np.linspace(0, len(with_lines) - 1, n_checked).astype(int)) if with_lines else []
    picks = [with_lines[int(i)] for i in idx]
    rows = []
    for t_ns, live in picks:
        upto = [r for r in logged if r.log_time_ns <= t_ns and r.topic != "estimate"]
        same = batch(upto)
        same_frames = batch(with_joints_for_frames(upto, [r for r in logged if r.log_time_ns > t_ns]))
        anchor = batch([r for r in logged[:live["stats"]["live"]["batch_messages"]] if r.topic != "estimate"])
        if same is None:
            rows.append({"lines": live["stats"]["line_detections"], "note": "no batch answer for these data yet"})
            continue
        d = sigma_distances(live, same)
        d_anchor = sigma_distances(anchor, same) if anchor is not None else {}
        d_frames = sigma_distances(live, same_frames) if same_frames is not None else {}
        name = max(d, key=d.get)
        rows.append({"lines": live["stats"]["line_detections"],
                     "folded_since_batch": live["stats"]["live"]["frames_folded_since_batch"],
                     "worst": name, "sigma": round(d[name], 2), "all": {k: round(v, 2) for k, v in d.items()},
                     "sigma_same_frames": round(max(d_frames.values(), default=0.0), 2),
                     "anchor_batch_sigma": round(max(d_anchor.values(), default=0.0), 2),
                     "batch_sigmas": {k: (same.get(k) or {}).get("sigma") for k in ("time_offset", "scale_error",
                                                                                   "rotation_error")}})
    checked = [r for r in rows if "sigma" in r]
    return {"drained": drained, "replay_s": replay_s, "published": len(published), "with_lines": len(with_lines),
            "live_divergence": status["live_divergence"], "rows": rows,
            "worst_sigma": max((r["sigma"] for r in checked), default=None),
            "over_goal": sum(r["sigma"] > GOAL_SIGMA for r in checked),
            "over_goal_same_frames": sum(r["sigma_same_frames"] > GOAL_SIGMA for r in checked),
            "unstable": sum(r["anchor_batch_sigma"] > GOAL_SIGMA for r in checked)}


def records_of(path: Path):
    recs = list(read_log(path))
    t0 = recs[0].log_time_ns
    return [(r.topic, (r.log_time_ns - t0) * 1e-9, r.data) for r in recs]


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--checked", type=int, default=12, help="published estimates compared per run")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--log", type=Path, default=EXAMPLE)
    p.add_argument("--label", help="what tree was measured, for the JSON (e.g. 'git archive of abc123')")
    p.add_argument("--json", type=Path, default=Path(DEFAULT_JSON))
    args = p.parse_args(argv)
    if not args.log.exists():
        sys.exit(f"live_vs_batch: {args.log} not found")
    records = records_of(args.log)
    runs = []
    t_run = time.perf_counter()
    load_start = os.getloadavg()
    for k in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="live_vs_batch-") as tmp:
            r = one_run(records, args.speed, args.checked, Path(tmp))
        runs.append(r)
        print(f"run {k + 1}: worst {r['worst_sigma']} sigma, {r['over_goal']} of {len(r['rows'])} checked over "
              f"{GOAL_SIGMA:g}, {r['unstable']} where the anchor's batch was itself over {GOAL_SIGMA:g}; "
              f"max live divergence seen by the service {r['live_divergence']['max_sigma']:.1f}; rows "
              + " ".join(f"{x.get('lines')}:{x.get('worst')}={x.get('sigma')}(anchor {x.get('anchor_batch_sigma')}, "
                         f"same frames {x.get('sigma_same_frames')})"
                         for x in r["rows"]), flush=True)
    worst = [r["worst_sigma"] for r in runs if r["worst_sigma"] is not None]
    result = {"meta": {"command": command_line("live_vs_batch.py", argv),
                       "date": dt_module.datetime.now(dt_module.timezone.utc).isoformat(timespec="seconds"),
                       "machine": machine(), "nproc": nproc(), "git": git_describe(),
                       "runtime_s": time.perf_counter() - t_run, "load_average_start": load_start,
                       "load_average_end": os.getloadavg(), "log": str(args.log.name), "speed": args.speed,
                       "label": args.label},
              "runs": runs,
              "summary": {"runs": len(runs), "worst_sigma": max(worst, default=None),
                          "runs_within_goal": sum(r["over_goal"] == 0 for r in runs),
                          "checked": sum(len(r["rows"]) for r in runs),
                          "over_goal": sum(r["over_goal"] for r in runs),
                          "over_goal_same_frames": sum(r["over_goal_same_frames"] for r in runs),
                          "worst_sigma_same_frames": max((x["sigma_same_frames"] for r in runs for x in r["rows"]
                                                          if "sigma" in x), default=None),
                          "unstable_anchor": sum(r["unstable"] for r in runs)}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, result)
    print(f"summary: {result['summary']}\nwrote {args.json}")
    return result


if __name__ == "__main__":
    main()
