"""Why the live fold across the example's join differs from the batch in dz: the anchor's Gaussian and a curved ridge.

A diagnostic (offline, deterministic), for the checks that ``benchmarks/live_fold_accuracy.py`` finds ~3 batch
sigmas off in dz once the following (40 cm from where the test motion saw the line) has determined da. For each
cut ``k`` (the batch of the example's messages before line frame ``k``: the live anchor):

- **ridge**: the same batch with da held ``--held`` anchor sigmas off its answer (a tight prior on da added to
  the line block) against what the anchor's Gaussian predicts for dz there (its conditional mean given da, the
  only thing a live fold can know of the anchor's frames). A test motion across the line fixes the footprints'
  motion across the line as seen by the rotated camera: ``(1 + dz) ~ cos(da - da*)``, so the frames' best dz
  bends by ``-(1 + dz) t^2 / 2`` for da moved by ``t``, a term no Gaussian holds. ``bend`` is that
  coefficient, measured: ``2 (dz_held - dz_gaussian) / t^2``.
- **fold** (``--until K``): the line frames up to K folded on the anchor with the live service's further passes
  (``live_fold_accuracy``'s "watched"), against the batch of the same frames; ``predicted_dz`` is the
  bend's share of the difference, ``-bend (da_batch - da_anchor)^2 / 2``.
- **reference_swap** (with ``--until``): the batch of the same frames solved on the live fold's continued
  reference (its join across the gap, ``IncrementalLine._continue_at``) instead of its own: if that moved the
  batch, the continuation would be the cause.

    python benchmarks/anchor_ridge.py                       # cuts 60 70 90 120 130, folded up to frame 170
    python benchmarks/anchor_ridge.py --cuts 130 --until 160 180

Results: ``benchmarks/results/anchor_ridge.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import contextlib
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

import live_fold_accuracy as lfa  # noqa: E402
from provenance import finish  # noqa: E402
from soak import sigma_distances  # noqa: E402
import eyesync.service.estimator as estimator  # noqa: E402
import eyesync.service.line_problem as line_problem  # noqa: E402
from eyesync.service.frame_ledger import used_by_batch  # noqa: E402
from eyesync.service.graph import DA_KEY  # noqa: E402
from eyesync.service.incremental import joint_step, joints_after  # noqa: E402
from eyesync.service.messages import parse  # noqa: E402

DEFAULT_JSON = Path("benchmarks/results/anchor_ridge.json")
DZ, DA = 7, 8  # in the anchor's variables [X (6), dt, dz, da, ...]


@contextlib.contextmanager
def da_held(value: float, sigma: float = 1e-7):
    """Batch solves with da held at ``value`` (rad): a prior of ``sigma`` added to the line block's priors."""
    build = estimator.build_line_data

    def held(*args, **kwargs):
        data = build(*args, **kwargs)
        data.priors.add(gtsam.PriorFactorVector(DA_KEY, np.array([value]), gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
        return data

    estimator.build_line_data = held
    try:
        yield
    finally:
        estimator.build_line_data = build


@contextlib.contextmanager
def reference(curve):
    """Batch solves whose line block takes ``curve`` as its reference (whatever the points would build)."""
    cls = line_problem.ReferenceCurve

    class Given:
        @staticmethod
        def from_polyline(xy, knot_spacing):
            return curve

    line_problem.ReferenceCurve = Given
    try:
        yield
    finally:
        line_problem.ReferenceCurve = cls


def gaussian_dz(anchor, t: float) -> float:
    """dz of the anchor's Gaussian at its conditional mean given da = da_anchor + ``t``."""
    H = anchor.info
    rest = [i for i in range(len(H)) if i != DA]
    shift = -np.linalg.solve(H[np.ix_(rest, rest)], H[rest, DA] * t)
    return float(anchor.state.dz + shift[rest.index(DZ)])


def ridge(messages, n: int, anchor, held_sigmas: float) -> dict:
    """The batch of ``messages[:n]`` with da held ``held_sigmas`` anchor sigmas off, against the Gaussian."""
    sigma_da = float(np.sqrt(np.linalg.pinv(anchor.info)[DA, DA]))
    t = -held_sigmas * sigma_da
    with da_held(anchor.state.da + t):
        _, held, _ = lfa.batch(messages[:n])
    dz_held, dz_gauss = held["scale_error"]["value"], gaussian_dz(anchor, t)
    return {"da": anchor.state.da, "sigma_da": sigma_da, "dz": anchor.state.dz, "t": t, "dz_held": dz_held,
            "dz_gaussian": dz_gauss, "bend": 2.0 * (dz_held - dz_gauss) / t**2, "cos_law": -(1.0 + anchor.state.dz)}


def fold(messages, line_index, joint_stamps, cut: int, N: int, anchor, anchor_est) -> dict:
    """The next ``N`` frames folded on the anchor (with the further passes) against the batch of the same frames,
    and that batch solved on the live fold's reference."""
    n = line_index[cut]
    step = joint_step(joint_stamps[:, 1])
    last = parse(*messages[line_index[cut + N - 1]])
    m = lfa.ready_index(messages, joint_stamps, last.stamp + anchor.state.dt + joints_after(step) * step)
    same_est, same, lines = lfa.batch(messages[:m])
    unused = [f for f in lines if not used_by_batch(f[0], f[1].stamp, n_messages=n, stamp_limit=anchor.stamp_limit)]
    live, _ = lfa.live_fold(anchor, unused, (same_est.joints.stamps, same_est.joints.positions), "watched")
    est = live.estimate(anchor_est)
    with reference(live.curve):
        _, swapped, _ = lfa.batch(messages[:m])
    g = {k: {"live": est[k]["value"], "batch": same[k]["value"], "sigma": same[k]["sigma"]}
         for k in ("scale_error", "rotation_error")}
    return {"N": N, "live_vs_batch": {k: round(v, 2) for k, v in sigma_distances(est, same).items()},
            "values": g, "live_minus_batch_dz": est["scale_error"]["value"] - same["scale_error"]["value"],
            "da_moved": same["rotation_error"]["value"] - anchor.state.da,
            "reference_swap_vs_batch": {k: round(v, 2) for k, v in sigma_distances(swapped, same).items()}}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--log", type=Path, default=lfa.EXAMPLE)
    p.add_argument("--cuts", type=int, nargs="+", default=[60, 70, 90, 120, 130], help="line frame indices of the anchors")
    p.add_argument("--until", type=int, nargs="*", default=[170],
                   help="line frame indices each anchor's fold reaches (none: the ridge only); the example's "
                        "following starts at 130 and determines da from ~150 on")
    p.add_argument("--held", type=float, default=1.0, help="da held this many anchor sigmas below the anchor's")
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    args = p.parse_args(argv)
    if not args.log.exists():
        sys.exit(f"anchor_ridge: {args.log} not found")
    t0 = time.perf_counter()
    messages = lfa.load(args.log)
    line_index = [i for i, (t, _) in enumerate(messages) if t == "camera/line"]
    joint_stamps = np.array([(i, parse(t, b).stamp) for i, (t, b) in enumerate(messages) if t == "joint_states"])
    rows = []
    for cut in args.cuts:
        est, anchor_est, _ = lfa.batch(messages[:line_index[cut]])
        anchor = est.last_line_anchor
        if anchor is None or anchor.system.curve is None or anchor_est is None:
            rows.append({"cut": cut, "note": "no line anchor"})
            continue
        row = {"cut": cut, "ridge": ridge(messages, line_index[cut], anchor, args.held), "folds": []}
        r = row["ridge"]
        print(f"cut {cut}: da {r['da']:+.4f} +- {r['sigma_da']:.4f}, held at {r['da'] + r['t']:+.4f}: dz "
              f"{r['dz_held']:.6f}, the Gaussian {r['dz_gaussian']:.6f}: bend {r['bend']:+.3f} "
              f"(cos law {r['cos_law']:+.3f})", flush=True)
        for N in (k - cut for k in args.until):
            if N < 1 or cut + N > len(line_index):
                continue
            f = fold(messages, line_index, joint_stamps, cut, N, anchor, anchor_est)
            f["predicted_dz"] = -r["bend"] * f["da_moved"] ** 2 / 2.0
            row["folds"].append(f)
            print(f"  N {N}: live - batch dz {f['live_minus_batch_dz']:+.2e} (bend predicts {f['predicted_dz']:+.2e}; "
                  f"{f['live_vs_batch'].get('scale_error', float('nan')):.2f} sigma), da moved {f['da_moved']:+.4f}; "
                  f"batch on the live reference vs batch: worst "
                  f"{max(f['reference_swap_vs_batch'].values(), default=float('nan')):.2f} sigma", flush=True)
        rows.append(row)
    return finish({"log": args.log.name, "cuts": args.cuts, "until": args.until, "held_sigmas": args.held,
                   "rows": rows}, "anchor_ridge.py", argv, t0, args.json)


if __name__ == "__main__":
    sys.exit(main())
