"""The live fold against the batch answer of the same data, offline and deterministic (no Zenoh, no timing).

Issue 15 asks that the live estimate stay within 3 sigma of the batch answer of the same data at every
published moment (``benchmarks/live_vs_batch.py`` measures that on real services, where when a batch
answer comes depends on the machine). Here the two tiers are replayed without timing on an example log:

- for each cut (a line frame index ``k``), the batch solve of the log's messages before line frame ``k``
  (``Estimator.solve`` and ``Estimator.last_line_anchor``, as the batch child does) is the anchor;
- the next ``N`` line frames (``--frames``) are folded into it one at a time, each once its joint states
  have arrived, as the live service does at 1x (``incremental.refold_at``, with the batch child's rule of
  which frames the anchor's solve did not use: ``frame_ledger.used_by_batch``);
- the live estimate (``IncrementalLine.estimate``) is compared with the batch solve of the messages up to
  the one that made the N-th frame ready, in that batch's sigmas (``soak.sigma_distances``: X's
  translation per axis, dt, dz, da). The anchor's own batch is compared with it too ("anchor"): where it
  is far, the batch answer itself jumped between the two prefixes.

``--variant`` runs the same fold with a change, to find what the error comes from: ``refold`` folds the
frames together, ``REFOLD_CHUNK`` a fold (the batch child's refold of the frames that came during its
solve, and the service's when it is behind); ``second_pass`` folds the same frames again at the live estimate (``IncrementalLine.relinearized``);
``watched`` does so as the service with ``relinearize_live`` (the default) does: whenever
``IncrementalLine.relinearization_due`` (past 2/3 of ``diverge_sigma`` from its linearization point, in its own
sigmas, a frame since the last pass, at most 4 folds again a frame), refolding ``REFOLD_CHUNK`` frames at a time;
its rows count the frames the passes folded again (``refolded``). The default run (``plain`` and ``watched``)
takes ~40 s.

    python benchmarks/live_fold_accuracy.py                       # cuts every 10 frames, N = 5 20 50 100
    python benchmarks/live_fold_accuracy.py --cuts 100 150 --frames 20

Results: ``benchmarks/results/live_fold_accuracy.json``.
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

from provenance import finish  # noqa: E402
from soak import sigma_distances  # noqa: E402
from eyesync.factors.errors import EyesyncError  # noqa: E402
from eyesync.service.estimator import Estimator  # noqa: E402
from eyesync.service.frame_ledger import used_by_batch  # noqa: E402
from eyesync.service.incremental import IncrementalLine, joint_step, joints_after, refold_at  # noqa: E402
from eyesync.service.log import read_log  # noqa: E402
from eyesync.service.messages import parse  # noqa: E402
from eyesync.service.server import ServiceConfig  # noqa: E402

EXAMPLE = REPO.parent / "shared" / "examples" / "three_phases.mcap"
DEFAULT_JSON = Path("benchmarks/results/live_fold_accuracy.json")
GOAL_SIGMA = 3.0
VARIANTS = ("plain", "refold", "second_pass", "watched")


def load(path: Path) -> list[tuple[str, bytes]]:
    """The log's messages as the service forwards them to its batch child: (topic, payload), no Estimates."""
    return [(r.topic, r.data) for r in read_log(path) if r.topic != "estimate"]


def batch(messages: list[tuple[str, bytes]]) -> tuple[Estimator, dict | None, list]:
    """``Estimator`` of ``messages`` solved, its Estimate (None: no answer) and its (index, LineDetection)s."""
    est, lines = Estimator(), []

    def on_message(i: int, topic: str, accepted: bool) -> None:
        if accepted and topic == "camera/line":
            lines.append((i, est.lines[-1]))

    est.add_all(messages, on_message)
    try:
        return est, est.solve(), lines
    except EyesyncError:
        return est, None, lines


def ready_index(messages, joint_stamps: np.ndarray, after: float) -> int:
    """Messages up to the first joint state stamped at or past ``after`` (s): the moment a frame is ready."""
    i = int(np.searchsorted(joint_stamps[:, 1], after, side="left"))
    return int(joint_stamps[i, 0]) + 1 if i < len(joint_stamps) else len(messages)


def live_fold(anchor, frames, joints, variant: str):
    """The frames folded one at a time at ``anchor`` (``refold_at``); ``second_pass``: then all of them again at
    that estimate (``IncrementalLine.relinearized``, what the service does past ``diverge_sigma``)."""
    if variant == "refold":  # all at once, REFOLD_CHUNK frames a fold: the batch child's refold at a new anchor
        return refold_at(anchor, frames, joints)
    live = IncrementalLine(anchor)
    folded = []
    for f in frames:
        live, done = refold_at(anchor, [f], joints, live)
        folded += done
    if variant == "watched":  # the service with relinearize_live: a second pass once past diverge_sigma
        return _watched(anchor, frames, joints)
    if variant == "second_pass" and live.frames:
        again = live.relinearized()
        for f in frames:
            if f[0] in folded:
                again, _ = refold_at(again.anchor, [f], joints, again)
        live = again
    return live, folded


def _watched(anchor, frames, joints):
    """Each frame folded, the estimate's divergence measured as the service does when it publishes
    (``IncrementalLine.estimate``); when ``IncrementalLine.relinearization_due`` (past
    ``ServiceConfig.diverge_sigma``), the frames so far folded again at the live estimate."""
    live, folded = IncrementalLine(anchor), []
    for f in frames:
        try:
            live, done = refold_at(live.anchor, [f], joints, live)
        except EyesyncError:  # the service counts it (last_error) and goes on without the frame
            continue
        folded += done
        if not live.frames:
            continue
        live.estimate({})
        if live.relinearization_due(ServiceConfig.diverge_sigma):
            # folded again REFOLD_CHUNK at a time, as the service takes a pass (and a batch answer)
            try:
                live, _ = refold_at(live.anchor, [g for g in frames if g[0] in folded], joints, live.relinearized())
            except EyesyncError:  # a pass that cannot fold its frames is not taken here
                pass
    return live, folded


def one_cut(messages, line_index: list[int], joint_stamps: np.ndarray, cut: int, frames: list[int],
            variants: tuple[str, ...]) -> list[dict]:
    """Every N of ``frames`` folded into the batch solve of the messages before line frame ``cut``."""
    n = line_index[cut]
    est, anchor_est, _ = batch(messages[:n])
    anchor = est.last_line_anchor  # what the batch child hands the service
    rows = []
    for N in frames:
        if cut + N > len(line_index):
            continue
        last = messages[line_index[cut + N - 1]]
        dt = anchor.state.dt if anchor is not None else 0.0
        step = joint_step(joint_stamps[:, 1])
        m = ready_index(messages, joint_stamps, parse(*last).stamp + dt + joints_after(step) * step)
        same_est, same, lines = batch(messages[:m])
        row = {"cut": cut, "N": N, "messages": [n, m]}
        if same is None or anchor is None or anchor_est is None:
            row["note"] = "no batch answer"
            rows.append(row)
            continue
        unused = [f for f in lines if not used_by_batch(f[0], f[1].stamp, n_messages=n, stamp_limit=anchor.stamp_limit)]
        joints = (same_est.joints.stamps, same_est.joints.positions)
        d_anchor = sigma_distances(anchor_est, same)
        row["anchor"] = {k: round(v, 2) for k, v in d_anchor.items()}
        row["anchor_worst"] = round(max(d_anchor.values()), 2)
        for variant in variants:
            t0 = time.perf_counter()
            live, folded = live_fold(anchor, unused, joints, variant)
            d = sigma_distances(live.estimate(anchor_est), same)
            worst = max(d, key=d.get)
            row[variant] = {"folded_frames": len(folded), "used": live.frames, "worst": worst,
                            "sigma": round(d[worst], 2), "all": {k: round(v, 2) for k, v in d.items()},
                            "added_coefs": live.added_coefs, "divergence_sigma": round(live.divergence_sigma, 2),
                            "refolded": live.refolded,
                            "fold_s": round(time.perf_counter() - t0, 3)}
        rows.append(row)
    return rows


def _last_of_cut(rows: list[dict], variant: str) -> list[dict]:
    """Each cut's row with the most frames folded (its N folds include the smaller N's)."""
    last: dict[int, dict] = {}
    for r in rows:
        if variant in r and (r["cut"] not in last or r["N"] > last[r["cut"]]["N"]):
            last[r["cut"]] = r
    return list(last.values())


def table(rows: list[dict], variants: tuple[str, ...]) -> str:
    head = "| cut | N | anchor vs same batch (worst) | " + " | ".join(
        f"{v}: frames used, worst (sigma)" for v in variants) + " |"
    out = [head, "|" + "---|" * (3 + len(variants))]
    for r in rows:
        if "note" in r:
            out.append(f"| {r['cut']} | {r['N']} | {r['note']} |" + " |" * len(variants))
            continue
        cells = [f"{r[v]['used']}, {r[v]['worst']} {r[v]['sigma']:.2f}" + (" **over**" if r[v]["sigma"] > GOAL_SIGMA
                                                                             else "") for v in variants]
        out.append(f"| {r['cut']} | {r['N']} | {r['anchor_worst']:.2f} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--log", type=Path, default=EXAMPLE)
    p.add_argument("--cuts", type=int, nargs="+",
                   help="line frame indices of the anchors (default: every 10; 0: the board solution's anchor)")
    p.add_argument("--frames", type=int, nargs="+", default=[5, 20, 50, 100], help="frames folded (N)")
    p.add_argument("--variant", nargs="+", choices=VARIANTS, default=["plain", "watched"])
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    args = p.parse_args(argv)
    if not args.log.exists():
        sys.exit(f"live_fold_accuracy: {args.log} not found")
    t0 = time.perf_counter()
    messages = load(args.log)
    line_index = [i for i, (t, _) in enumerate(messages) if t == "camera/line"]
    joint_stamps = np.array([(i, parse(t, b).stamp) for i, (t, b) in enumerate(messages) if t == "joint_states"])
    cuts = args.cuts or list(range(10, len(line_index), 10))
    variants = tuple(args.variant)
    rows = []
    for cut in cuts:
        got = one_cut(messages, line_index, joint_stamps, cut, args.frames, variants)
        rows += got
        for r in got:
            print(json.dumps({k: r[k] for k in r if k in ("cut", "N", "anchor_worst", "note")}
                             | {v: (r[v]["worst"], r[v]["sigma"], r[v]["used"]) for v in variants if v in r}),
                  flush=True)
    checked = {v: [r[v]["sigma"] for r in rows if v in r] for v in variants}
    summary = {v: {"checked": len(s), "over_goal": int(sum(x > GOAL_SIGMA for x in s)),
                   "worst": max(s, default=None),
                   # folds per frame: the first fold of each, and the further passes' (largest N of each cut)
                   "folds_per_frame": round(1.0 + sum(r[v]["refolded"] for r in _last_of_cut(rows, v))
                                            / max(sum(r[v]["used"] for r in _last_of_cut(rows, v)), 1), 2),
                   "over_goal_on_stable_anchor": int(sum(r[v]["sigma"] > GOAL_SIGMA and r["anchor_worst"] <= GOAL_SIGMA
                                                         for r in rows if v in r))}
               for v, s in checked.items()}
    print(table(rows, variants))
    print(f"summary: {summary}")
    return finish({"log": args.log.name, "cuts": cuts, "frames": args.frames, "rows": rows, "summary": summary},
                  "live_fold_accuracy.py", argv, t0, args.json)


if __name__ == "__main__":
    sys.exit(main())
