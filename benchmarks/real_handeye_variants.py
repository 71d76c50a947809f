"""Why X spreads more across folds when the JAKA Zu7's DH corrections are fitted: the estimator's variants.

For each variant (the kinematic model, the identifiability cutoff, the corrections' prior scale, the noise
model: ``EstimatorConfig`` fields), on the 45 JAKA views (``real_handeye.py``'s data):

- the 5-fold held-out RMS (px) and X fold spread (mm) of partition seed 0 (``real_handeye.py``'s figures),
- the same averaged over ``--partitions`` random partitions (the spread of one partition is one draw),
- the leave-one-view-out jackknife of X's translation (mm; no partition) and the leave-one-view-out RMS.

    python benchmarks/real_handeye_variants.py [--partitions 8] [--only NAME ...]

writes ``benchmarks/results/real_handeye_variants.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

from held_out import fold_spread_over_partitions, jackknife_x_spread  # noqa: E402
from provenance import finish  # noqa: E402
from real_handeye import DATA, load_views  # noqa: E402


def _ratio(min_information: float) -> float:
    """``undetermined_ratio`` whose cutoff is ``min_information`` (estimator: 1 / r^2 - 1)."""
    return (1.0 + min_information) ** -0.5


# name -> (kinematic model, EstimatorConfig fields)
VARIANTS = {
    "fixed": ("fixed", {}),
    "dh (defaults: auto's choice)": ("dh", {}),
    "dh, cutoff 6": ("dh", {"undetermined_ratio": _ratio(6.0)}),
    "dh, cutoff 15": ("dh", {"undetermined_ratio": _ratio(15.0)}),
    "dh, cutoff 100": ("dh", {"undetermined_ratio": _ratio(100.0)}),
    "dh, priors x0.5": ("dh", {"length_sigma": 5e-4, "twist_sigma": 1e-3}),
    "dh, priors x0.25": ("dh", {"length_sigma": 2.5e-4, "twist_sigma": 5e-4}),
    "dh, priors x2 (the evidence's scale)": ("dh", {"length_sigma": 2e-3, "twist_sigma": 4e-3}),
    "dh, 0.25 px + 5e-4 rad joints": ("dh", {"default_pixel_sigma": 0.25, "default_joint_sigma": 5e-4}),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--partitions", type=int, default=8)
    ap.add_argument("--only", nargs="*", default=None, help="variant names (default: all)")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "real_handeye_variants.json")
    args = ap.parse_args(argv)
    if not (args.data / "derived" / "views.csv").exists():
        print(f"real_handeye_variants: no JAKA data at {args.data}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    setup, views = load_views(args.data)
    rows = {}
    print(f"{'variant':40s} {'seed-0 px':>9s} {'spread':>7s} | {'mean px':>7s} {'spread':>7s} | {'jackknife':>9s} {'LOO px':>7s}")
    for name in args.only or VARIANTS:
        kinematics, config = VARIANTS[name]
        parts = fold_spread_over_partitions(setup, views, args.folds, range(args.partitions), kinematics, config)
        jk = jackknife_x_spread(setup, views, kinematics, config, log=lambda *_: None)
        rows[name] = {"kinematics": kinematics, "config": config, "partitions": parts, "jackknife": jk}
        print(f"{name:40s} {parts['heldout_rms_px'][0]:9.3f} {parts['X_t_fold_spread_mm'][0]:7.2f} | "
              f"{parts['mean_heldout_rms_px']:7.3f} {parts['mean_X_t_fold_spread_mm']:7.2f} | "
              f"{jk['X_t_jackknife_rss_mm']:9.2f} {jk['loo_rms_px']:7.3f}", flush=True)
    result = {"views": len(views), "folds": args.folds, "variants": rows}
    return finish(result, "real_handeye_variants.py", argv, t0, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
