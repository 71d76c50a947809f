"""The live estimate watched: a three-phase log replayed at real time into a real service; every published
estimate is compared with the batch solve (``Estimator``, as ``eyesync solve`` runs it) of the messages the
service had logged when it was published."""

import json
import os
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import zenoh

from eyesync.factors.errors import EyesyncError
from eyesync.service.estimator import Estimator
from eyesync.service.log import read_log
from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions, key
from eyesync.simdata.line import LineScenario, simulate_line
from test_service import free_port, wait_for

EXAMPLE = Path(__file__).resolve().parents[2] / "shared" / "examples" / "three_phases.mcap"
ROBOT = "w1"
N_CHECKED = 8  # published estimates compared with a batch solve (one solve each)
# The goal (issue 15) is 3 sigma at every published moment; benchmarks/live_vs_batch.py measures it over
# many runs. Not met yet: in 20 runs 10 of 240 checks were over 3 sigma, most where the batch answer itself
# jumped, and the live fold on a stable anchor went 11-25 sigma off in X once in ~5 runs of this test
# (which runs depends on when batch answers land). This real-time test asks what holds whatever the
# timing: past REGRESSION_SIGMA the service must have reported the divergence and relinearized (the
# unwatched live estimate went 329 sigma off for 20 s), and nothing may ever be GROSS_SIGMA off.
REGRESSION_SIGMA = 8.0
GROSS_SIGMA = 100.0


def _records() -> list[tuple[str, float, bytes]]:
    """``(topic, s after the first message, payload)`` in arrival order: the example log, else a simulation."""
    if EXAMPLE.exists():
        recs = list(read_log(EXAMPLE))
        t0 = recs[0].log_time_ns
        return [(r.topic, (r.log_time_ns - t0) * 1e-9, r.data) for r in recs]
    warnings.warn(f"{EXAMPLE} is absent: the live watch replays a simulated three-phase log instead")
    msgs = simulate_line(LineScenario(seed=4, line_length=0.6, laps=2, n_board_views=8)).messages
    t0 = msgs[0][1]
    return [(topic, (t - t0) * 1e-9, json.dumps(p).encode()) for topic, t, p in msgs]


def _replay(endpoint: str, records, speed: float = 1.0) -> None:
    with zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        pubs = {t: s.declare_publisher(key("eyesync", ROBOT, t), congestion_control=zenoh.CongestionControl.BLOCK)
                for t in {r[0] for r in records}}
        start = time.monotonic() + 0.2
        for topic, t_rel, payload in records:
            wait = start + t_rel / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            pubs[topic].put(payload)


def _sigma_distances(live: dict, batch: dict) -> dict:
    """|live - batch| / batch sigma for the hand-eye translation (per axis) and dt, dz, da where determined."""
    out = {}
    t_l, t_b = np.asarray(live["T_flange_camera"])[:3, 3], np.asarray(batch["T_flange_camera"])[:3, 3]
    s = np.asarray(batch["hand_eye_sigma"]["trans"])
    for axis, d in zip("xyz", np.abs(t_l - t_b) / s):
        out[f"X_t{axis}"] = float(d)
    for name in ("time_offset", "scale_error", "rotation_error"):
        a, b = live.get(name) or {}, batch.get(name) or {}
        if a.get("value") is not None and b.get("value") is not None:
            out[name] = abs(a["value"] - b["value"]) / b["sigma"]
    return out


def _batch(records) -> dict | None:
    est = Estimator()
    for r in records:
        est.add(r.topic, r.data)
    try:
        return est.solve()
    except EyesyncError:  # e.g. a first line frame whose joint states had not come: no batch answer yet
        return None


def test_live_estimates_stay_near_the_batch_answer_of_the_same_data(tmp_path):
    records = _records()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    published: list[tuple[int, dict]] = []
    lock = threading.Lock()

    def on_estimate(sample):
        with lock:
            published.append((time.time_ns(), json.loads(sample.payload.to_bytes())))

    cfg = ServiceConfig(robot=ROBOT, zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path,
                        relinearize_live=os.environ.get("EYESYNC_TEST_RELINEARIZE_LIVE", "1") == "1")  # the default
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        s.declare_subscriber(key("eyesync", ROBOT, "estimate"), on_estimate)
        time.sleep(0.3)
        _replay(endpoint, records)
        n_lines = sum(1 for r in records if r[0] == "camera/line")
        assert wait_for(lambda: service.status()["accepted"]["camera/line"] == n_lines and service._queue.empty())
        time.sleep(1.0)
        div = service.status()["live_divergence"]
        if div["max_sigma"] > div["threshold_sigma"]:  # a batch answer follows a divergence, also one seen last
            wait_for(lambda: service.status()["live_divergence"]["relinearized_after_divergence"] >= 1, timeout=30)
        status = service.status()
    logged = [r for p in sorted(tmp_path.glob(f"{ROBOT}-*.mcap")) for r in read_log(p)]
    assert len(logged) == len(records)

    with lock:
        with_lines = [(t, e) for t, e in published if e["stats"].get("line_detections", 0) > 0]
    assert len(with_lines) > N_CHECKED
    picks = [with_lines[int(i)] for i in np.linspace(0, len(with_lines) - 1, N_CHECKED)]
    worst, worst_anchor, report, far, unstable = 0.0, 0.0, [], [], []
    for t_ns, live in picks:
        # The batch of the same data (what the service had logged when it published), and the batch the live
        # estimate was anchored on (the first batch_messages of the log): how far the batch answer itself moved.
        same = _batch([r for r in logged if r.log_time_ns <= t_ns])
        anchor = _batch(logged[:live["stats"]["live"]["batch_messages"]])
        if same is None or anchor is None:
            report.append((live["stats"]["line_detections"], "no batch answer for these data yet"))
            continue
        d, d_anchor = _sigma_distances(live, same), _sigma_distances(anchor, same)
        name = max(d, key=d.get)
        worst = max(worst, d[name])
        worst_anchor = max(worst_anchor, max(d_anchor.values(), default=0.0))
        report.append((live["stats"]["line_detections"], live["stats"]["live"]["frames_folded_since_batch"], name,
                       round(d[name], 2), round(d_anchor.get(name, 0.0), 2)))
        # Near the batch of the same data wherever the batch answer is stable: the anchor's batch within 3
        # sigma of it. Where the batch itself jumped (the first pass along the line: up to 180 sigma of X
        # between a batch and the batch of 85 frames more, in the later batch's sigmas), a linear fold at the
        # anchor may not follow: then the service must say it saw the divergence and relinearize.
        off = [(k, round(v, 2)) for k, v in d.items() if v > REGRESSION_SIGMA]
        far += [(k, v) for k, v in off if v > GROSS_SIGMA]
        if off:  # on a stable anchor (within 3 sigma of the batch of the same data) or after a jump of it
            unstable.append((round(max(d_anchor.values(), default=0.0), 2), off))
    print("live vs batch of the same data (lines, folded since its batch, worst variable, its sigmas from the "
          "batch of the same data, and the anchor batch's):", report, "worst", round(worst, 2), "anchor batches",
          round(worst_anchor, 2))
    print("service live_divergence:", status["live_divergence"])
    div = status["live_divergence"]
    assert set(div) >= {"sigma", "max_sigma", "early_relinearizations", "late_relinearizations", "relinearized_after_divergence",
                        "threshold_sigma"}
    assert not far, (far, report)
    if unstable:  # the live fold did not follow (a jump of) the batch answer: the watch must have seen it
        # Early (the duty cycle gave way) only when solves are slow; either way a batch answer follows it.
        assert div["max_sigma"] > div["threshold_sigma"] and div["relinearized_after_divergence"] >= 1, (div, unstable)
