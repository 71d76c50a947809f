"""Cost per ``sensor_msgs/JointState`` of the ROS 2 bridge's decode (``clients/ros2``); goal <= 20 us.

Four figures per message, each the mean over a run of ``--messages`` distinct serialized messages
(an arm's 6 joints plus 2 gripper fingers, as a ROS driver publishes them; Jazzy definitions):

- **rosbags decode**: rosbags' generic ``deserialize_cdr`` (4-byte encapsulation header included);
- **specialised decode**: ``clients.ros2.messages.JointStateDecoder``, what the bridge uses (written
  because rosbags' decoder was over the goal on a loaded machine; checked against rosbags on every
  message of the run here, and on random ones in tests/test_ros2_bridge.py);
- **to contract**: the specialised decode + the contract's JointState (stamp from the header, the
  robot's 6 joints picked by name, checks) + rmw_zenoh's attachment decoded for ``seq``;
- **to contract + JSON**: the same plus the ``orjson`` bytes the bridge puts (everything but Zenoh).

``--runs`` runs (3 by default) give the spread: the figures are the runs' median, min and max.
One process, one thread; Zenoh's own receive cost is not in them.

``--end-to-end`` adds the whole path over Zenoh on loopback: a publisher putting the same messages
as rmw_zenoh does (key, CDR, attachment) as fast as it can, a ``Ros2Bridge``, and a subscriber on
the contract key counting them; messages per second from the first put to the last one received,
all in one process (so the three share one interpreter and its GIL).

    python benchmarks/cdr_decode.py [--runs 3] [--messages 20000]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import orjson  # noqa: E402

from eyesync.clients.ros2.messages import (JOINT_STATE, JointOrder, JointStateDecoder, joint_state_message,  # noqa: E402
                                   typestore)
from eyesync.clients.ros2.wire import Attachment, decode_attachment, encode_attachment  # noqa: E402
from provenance import git_describe, run_meta, write_json  # noqa: E402

DEFAULT_JSON = Path("benchmarks/results/cdr_decode.json")
GOAL_US = 20.0
ROBOT = tuple(f"joint_a{i}" for i in range(1, 7))
ROS_NAMES = ["finger_left", "joint_a3", "joint_a1", "joint_a2", "joint_a6", "joint_a5", "joint_a4", "finger_right"]


def messages(store, n: int, rng: np.random.Generator) -> list[tuple[bytes, bytes]]:
    """``n`` distinct (CDR payload, attachment) pairs of an 8-joint JointState at 1 kHz."""
    JS, H = store.types[JOINT_STATE], store.types["std_msgs/msg/Header"]
    T = store.types["builtin_interfaces/msg/Time"]
    out = []
    for k in range(n):
        ns = 1_700_000_000 * 10**9 + k * 10**6
        msg = JS(header=H(stamp=T(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="base_link"), name=ROS_NAMES,
                 position=rng.uniform(-3, 3, 8), velocity=rng.normal(0, 0.1, 8), effort=np.zeros(0))
        out.append((bytes(store.serialize_cdr(msg, JOINT_STATE)), encode_attachment(Attachment(k + 1, ns, bytes(16)))))
    return out


def _run(store, data, what: str) -> float:
    """Mean seconds per message over ``data``."""
    order, fast, generic = JointOrder(ROBOT), JointStateDecoder(store), store.deserialize_cdr
    t0 = time.perf_counter()
    if what == "rosbags_decode":
        for payload, _ in data:
            generic(payload, JOINT_STATE)
    elif what == "specialised_decode":
        for payload, _ in data:
            fast(payload)
    elif what == "to_contract":
        for payload, att in data:
            out = joint_state_message(fast(payload), 0, order)
            out["seq"] = decode_attachment(att).sequence_number
    else:
        for payload, att in data:
            out = joint_state_message(fast(payload), 0, order)
            out["seq"] = decode_attachment(att).sequence_number
            orjson.dumps(out)
    return (time.perf_counter() - t0) / len(data)


def _check(store, data) -> None:
    """The specialised decoder reads every message as rosbags does: the figures are of a decoder that works."""
    fast = JointStateDecoder(store)
    for payload, _ in data:
        a, b = fast(payload), store.deserialize_cdr(payload, JOINT_STATE)
        if (a.sec, a.nanosec, list(a.name)) != (b.header.stamp.sec, b.header.stamp.nanosec, b.name) or \
                not np.array_equal(np.asarray(a.position), b.position):
            raise AssertionError("the specialised decoder differs from rosbags")


def _end_to_end(data, runs: int) -> dict:
    """Messages per second through Zenoh, the bridge and back out, ``runs`` times."""
    import threading

    import zenoh

    from eyesync.clients.ros2.bridge import Ros2Bridge, Ros2BridgeConfig
    from eyesync.clients.ros2.wire import dds_type_name, topic_key
    from eyesync.service.zenoh_io import ZenohOptions, free_port, key

    ros_ep, service_ep = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    cfg = Ros2BridgeConfig(robot="bench", service=ZenohOptions(connect=[service_ep]),
                           ros=ZenohOptions(connect=[ros_ep]), joints=list(ROBOT))
    ros_key = topic_key(0, "/joint_states", dds_type_name(JOINT_STATE), typestore("jazzy").hash_rihs01(JOINT_STATE))
    done, count = threading.Event(), [0]

    def on_sample(_):
        count[0] += 1
        if count[0] == len(data):
            done.set()

    rates = []
    with zenoh.open(ZenohOptions(listen=[ros_ep]).config()) as ros, \
            zenoh.open(ZenohOptions(listen=[service_ep]).config()) as service:
        service.declare_subscriber(key("eyesync", "bench", "joint_states"), on_sample)
        pub = ros.declare_publisher(ros_key, congestion_control=zenoh.CongestionControl.BLOCK)
        with Ros2Bridge(cfg):
            t_end = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < t_end:
                time.sleep(0.05)
            time.sleep(0.5)
            for _ in range(runs):
                count[0] = 0
                done.clear()
                t0 = time.perf_counter()
                for payload, att in data:
                    pub.put(payload, attachment=att)
                if not done.wait(120):
                    raise RuntimeError(f"only {count[0]} of {len(data)} messages came through the bridge")
                rates.append(len(data) / (time.perf_counter() - t0))
    return {"median_per_s": statistics.median(rates), "min_per_s": min(rates), "max_per_s": max(rates),
            "runs_per_s": rates, "messages_per_run": len(data)}


def report(results: dict) -> str:
    lines = [f"| per JointState (8 joints) | median of {results['runs']} runs (us) | min - max (us) | goal |",
             "|---|---|---|---|"]
    for name, r in results["cases"].items():
        lines.append(f"| {name} | {r['median_us']:.2f} | {r['min_us']:.2f} - {r['max_us']:.2f} | "
                     f"<= {GOAL_US:g} |")
    e2e = results.get("end_to_end")
    if e2e:
        lines.append(f"\nend to end over Zenoh (one process): median {e2e['median_per_s']:.0f} JointStates/s "
                     f"(runs {e2e['min_per_s']:.0f} - {e2e['max_per_s']:.0f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, write the JSON, print a table; returns the JSON dict."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--messages", type=int, default=20_000)
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    p.add_argument("--end-to-end", action="store_true", help="also the whole path over Zenoh on loopback")
    args = p.parse_args(argv)
    git, t0 = git_describe(), time.perf_counter()
    store = typestore("jazzy")
    data = messages(store, args.messages, np.random.default_rng(0))
    _check(store, data)
    _run(store, data[:1000], "rosbags_decode")  # warm-up: rosbags generates its decoder on first use
    cases = {}
    for what in ("rosbags_decode", "specialised_decode", "to_contract", "to_contract_json"):
        per = [_run(store, data, what) * 1e6 for _ in range(args.runs)]
        cases[what] = {"median_us": statistics.median(per), "min_us": min(per), "max_us": max(per),
                       "runs_us": per}
    results = {"runs": args.runs, "messages_per_run": args.messages, "goal_us": GOAL_US, "cases": cases,
               "rosbags_meets_goal": cases["rosbags_decode"]["max_us"] <= GOAL_US,
               "bridge_meets_goal": cases["to_contract_json"]["max_us"] <= GOAL_US}
    if args.end_to_end:
        results["end_to_end"] = _end_to_end(data, args.runs)
    meta = run_meta("cdr_decode.py", argv, git, time.perf_counter() - t0,
                    notes="Jazzy typestore; one process, one thread; no Zenoh")
    out = {"meta": meta, "results": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, out)
    print(report(results))
    return out


if __name__ == "__main__":
    main()
