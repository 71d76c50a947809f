"""Time of the live service's per-frame update alone: one line frame folded into the last batch solution.

Two cases on a simulated one-lap log (``simdata.line``, seed 4, 0.6 m of cable):

- **known line**: the anchor is a batch solve of 75 % of a two-lap log; the remaining frames revisit
  the line its reference covers;
- **new line**: the anchor is the board solution alone (``LineAnchor.from_board``); every line frame
  of the lap is folded in order, so the first starts the reference curve and the others continue it
  (``IncrementalLine._continue_reference``) as the robot moves onto new line.

Each frame is folded on its own (``IncrementalLine.fold``) with the joint states around it, as the
service does at real time; the figures are wall-clock per frame, in one process with nothing else
running (the service adds the GIL it shares with Zenoh's callbacks, and the batch child on the
other core: ``benchmarks/service_load.py``).

    python benchmarks/live_fold.py [--repeats 3] [--gap-ms 4] [--spin]

On this shared 2-core machine a fold after a sleep costs 2-3x one back to back (session 10: 0.24 -> 0.6-0.8 ms
p50 after 4 ms asleep, with the same code and data): what a fold touches is no longer in the caches. The
service's folds are of that kind (``status.frame_update_cpu_s``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads make them slower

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
from eyesync.factors.kernels import frame_fold, load_cached  # noqa: E402
from eyesync.service.estimator import Estimator  # noqa: E402
from eyesync.service.incremental import IncrementalLine  # noqa: E402
from eyesync.service.messages import parse  # noqa: E402
from eyesync.simdata.line import LineScenario, simulate_line  # noqa: E402

DEFAULT_JSON = Path("benchmarks/results/live_fold.json")


def _estimator(messages) -> Estimator:
    est = Estimator()
    for topic, _, payload in messages:
        est.add(topic, json.dumps(payload).encode())
    return est


def _wait(seconds: float, spin: bool) -> None:
    """``seconds`` asleep, or in a busy loop on the clock (``spin``: the core never idles)."""
    if not spin:
        time.sleep(seconds)
        return
    t = time.perf_counter()
    while time.perf_counter() - t < seconds:
        pass


def _case(messages, cut_frame: int, repeats: int, gap_s: float = 0.0, spin: bool = False) -> dict:
    """Fold every line frame from line frame ``cut_frame`` on into a batch solve of what came before,
    ``gap_s`` of sleep (or of a busy loop: ``spin``) before each (0: back to back)."""
    lines = [i for i, (t, _, _) in enumerate(messages) if t == "camera/line"]
    cut = lines[cut_frame]
    anchor = _estimator(messages[:cut])
    anchor.solve()
    full = _estimator(messages)
    stamps, positions = full.joints.stamps, full.joints.positions
    dets = [parse(t, json.dumps(p).encode()) for t, _, p in messages[cut:] if t == "camera/line"]
    windows = []
    for d in dets:  # the joint states the service would hand over: a margin of samples around the exposure
        i = int(np.searchsorted(stamps, d.stamp + anchor.last_line_anchor.state.dt))
        windows.append((stamps[max(i - 12, 0):i + 12].copy(), positions[max(i - 12, 0):i + 12].copy()))
    times, grew = [], []
    for _ in range(repeats):
        live = IncrementalLine(anchor.last_line_anchor)
        for d, w in zip(dets, windows):
            n = live.curve.n_coefficients if live.curve is not None else 0
            if gap_s:
                _wait(gap_s, spin)
            t0 = time.perf_counter()
            live.fold([d], w)
            times.append(time.perf_counter() - t0)
            grew.append(live.curve is not None and live.curve.n_coefficients != n)
    t, g = np.array(times) * 1e3, np.array(grew)
    out = {"frames": len(dets), "folded": live.frames, "repeats": repeats,  # folded: in one pass
           "fold_ms": {"p50": float(np.percentile(t, 50)), "p99": float(np.percentile(t, 99)), "max": float(t.max())},
           "frames_that_continued_the_reference": int(g.sum() // repeats)}
    if g.any():
        out["fold_ms_when_continuing"] = {"p50": float(np.percentile(t[g], 50)), "max": float(t[g].max())}
        out["fold_ms_otherwise"] = {"p50": float(np.percentile(t[~g], 50)), "p99": float(np.percentile(t[~g], 99))}
    return out


def report(results: dict) -> str:
    lines = ["| case | frames (folded) | fold p50 / p99 / max (ms) | frames continuing the reference (p50 ms) |",
             "|---|---|---|---|"]
    for name, r in results.items():
        f = r["fold_ms"]
        cont = r["frames_that_continued_the_reference"]
        extra = f" ({r['fold_ms_when_continuing']['p50']:.2f})" if cont else ""
        lines.append(f"| {name} | {r['frames']} ({r['folded']}) | {f['p50']:.2f} / {f['p99']:.2f} / "
                     f"{f['max']:.2f} | {cont}{extra} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, write the JSON, print a table; returns the JSON dict."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    p.add_argument("--gap-ms", type=float, default=4.0,
                   help="also the known-line case with this sleep before each fold, as in the service (0: not)")
    p.add_argument("--spin", action="store_true", help="wait --gap-ms in a busy loop instead of asleep")
    args = p.parse_args(argv)
    git, t0 = git_describe(), time.perf_counter()
    load_cached()  # as the service does at its start: else the first fold loads the fold kernels' code (~0.1 s)
    frame_fold.prepare()  # ... and its one-call fold (compiled on a fresh cache)
    two_laps = simulate_line(LineScenario(seed=4, line_length=0.6, laps=2, n_board_views=8)).messages
    one_lap = simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8)).messages
    n_lines = sum(t == "camera/line" for t, _, _ in two_laps)
    results = {"known line": _case(two_laps, int(0.75 * n_lines), args.repeats),
               "new line (from the board solution)": _case(one_lap, 0, args.repeats)}
    if args.gap_ms:  # the service's case: the worker sleeps between frames (20 ms apart at 1x, 4 ms at 5x)
        how = "in a busy loop" if args.spin else "asleep"
        results[f"known line, {args.gap_ms:g} ms {how} before each"] = _case(
            two_laps, int(0.75 * n_lines), args.repeats, args.gap_ms * 1e-3, args.spin)
    meta = run_meta("live_fold.py", argv, git, time.perf_counter() - t0,
                    notes="wall clock per frame, one frame per fold, one process; 30-point frames")
    out = {"meta": meta, "results": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, out)
    print(report(results))
    return out


if __name__ == "__main__":
    main()
