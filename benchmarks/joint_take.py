"""Time of taking joint states in: parse, check and add B of them at once, as the live service and the log do.

The live service's worker takes the joint states come since its last pass, 1-4 at a time at real
time and up to 64 when behind (``server._take_joint_states``); the batch solver and ``eyesync solve``
take a log's 256 at a time (``Estimator.add_all``). Each batch goes through
``plausibility.accept_joint_batch`` (``messages.joint_states_fast``, ``RobotClock.check_joint_batch``,
``SeqWindow.check_batch``) and into the live window (``JointWindow.add_batch``) or the log's buffer
(``JointBuffer.add_batch``). The figure is microseconds a state, best of ``--repeats`` over 20k
6-joint states in one process, nothing asleep between batches (the service's are slower after its
sleeps: ``benchmarks/live_fold.py`` says why).

    python benchmarks/joint_take.py [--sizes 1 4 16 64 256] [--repeats 3]

Another tree: ``PYTHONPATH`` of a folder holding a link ``eyesync`` to its checkout.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

from provenance import git_describe, run_meta, write_json  # noqa: E402
from eyesync.service.joint_buffer import JointBuffer, JointWindow, SeqWindow  # noqa: E402
from eyesync.service.messages import parse  # noqa: E402
from eyesync.service.plausibility import RobotClock, accept_joint_batch  # noqa: E402
from eyesync.simdata.board import BoardScenario, simulate_board  # noqa: E402

DEFAULT_JSON = Path("benchmarks/results/joint_take.json")
N_STATES = 20_000


def time_per_state(payloads: list[bytes], setup, size: int, into: str, repeats: int) -> float:
    """Best-of-``repeats`` seconds a state to take ``payloads`` ``size`` at a time ``into`` the live
    ``"window"`` or the log's ``"buffer"``."""
    best = np.inf
    for _ in range(repeats):
        clock, window, buffer = RobotClock(), JointWindow(), JointBuffer()
        seen = SeqWindow() if into == "window" else buffer.seen
        t0 = time.perf_counter()
        for k in range(0, len(payloads), size):
            stamps, seqs, positions = accept_joint_batch(payloads[k:k + size], setup, 6, clock, seen)
            if into == "window":
                window.add_batch(stamps, positions)
            else:
                buffer.add_batch(stamps, seqs, positions)
        best = min(best, (time.perf_counter() - t0) / len(payloads))
    return best


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, write the JSON, print a table; returns the JSON dict."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    args = p.parse_args(argv)
    git, t0 = git_describe(), time.perf_counter()
    setup = parse("setup", json.dumps(simulate_board(BoardScenario(n_views=3, seed=1)).setup).encode())
    rng = np.random.default_rng(0)
    payloads = [json.dumps({"stamp": 100.0 + 0.001 * i, "seq": i, "position": rng.uniform(-1, 1, 6).tolist()}).encode()
                for i in range(N_STATES)]
    rows = [{"size": b, **{f"{into}_us_per_state": 1e6 * time_per_state(payloads, setup, b, into, args.repeats)
                           for into in ("window", "buffer")}} for b in args.sizes]
    out = {"meta": run_meta("joint_take.py", argv, git, time.perf_counter() - t0,
                            notes=f"{N_STATES} 6-joint states, best of {args.repeats}, back to back"),
           "rows": rows}
    write_json(args.json, out)
    print("| states at once | live window (us a state) | log buffer (us a state) |\n|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['window_us_per_state']:.1f} | {r['buffer_us_per_state']:.1f} |")
    return out


if __name__ == "__main__":
    main()
