"""Where the long-log distance drift comes from: line logs with the noise switched on phase by phase.

The three-phase log of ``simdata.line`` is simulated twice with one seed (the motion does not depend
on the noise settings: ``simulate_line`` draws it from its own streams), once with noise and once
without; the log solved takes its joint states and line detections from the noisy copy only inside
the phases asked for (``--pixel-phases``, ``--joint-phases``). A bias that the following frames add
grows with ``--laps`` while the distance's sigma stays (the test motion alone decides the scale);
larger noise makes it visible on short logs (it grows with the noise variance).

The line residual carries its pixel scale to the current state (``rho = H0 / ((1 + dz) H)``,
``factors/line_factor.py``): that removed the drift this script found (session 7).

    python benchmarks/long_log_drift.py --laps 2 8 32 --pixel-sigma 3 --joint-noise 0 \
        --pixel-phases line_following [--seeds 0 1 2]

Measured (seeds 0-2, kinematics fixed; distance error mean +- its standard error, mm; the reported
sigma in brackets):

- 3 px on the following frames only, no joint noise: 2 / 8 / 32 laps +0.023 +- 0.016, +0.011 +-
  0.006, +0.015 +- 0.005 (0.20) (session 7). Before the fix (session 6, git 20788de): 32 laps
  -0.668 +- 0.010, 8 laps -0.169 +- 0.006; a residual divided by (1 + dz) alone drifted the other
  way, +2.9 at 8 laps.
- joint noise 2e-4 rad on the following frames only (0.3 px everywhere): 8 / 32 laps -0.058 +- 0.042,
  -0.080 +- 0.015 (0.14) (session 7); before -0.376 +- 0.042 and -0.617 +- 0.011.

Cause (before the fix): the residual was the reconstructed point's distance from the curve in metres times a fixed
px-per-metre weight; its Jacobian along every direction that scales the reconstruction (dz, the
camera's height through X and the robot) holds the measured pixel, so the noise of the measurement
is in the regressor (errors in variables) and least squares shrinks that scale a little per point.
"""


from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads only slow them down

import argparse
import json
import time
from pathlib import Path

import numpy as np

from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.simdata.line import LineScenario, simulate_line

PHASES = ("board", "test_motion", "line_following")


def _phase_of(t: float, phases: dict) -> str | None:
    for name, (a, b) in phases.items():
        if a <= t <= b:
            return name
    return None


def composed_messages(noisy, clean, joint_phases: set[str], pixel_phases: set[str]) -> list[tuple[str, int, dict]]:
    """The noisy log's messages with joint states and line detections outside the given phases made noise-free."""
    phases, dt = noisy.truth["phases"], noisy.truth["time_offset"]
    out = []
    for (topic, log_ns, p_noisy), (topic_c, _, p_clean) in zip(noisy.messages, clean.messages, strict=True):
        if topic != topic_c:
            raise RuntimeError("the noisy and the noise-free simulations differ in their messages")
        if topic == "joint_states":
            keep = _phase_of(p_noisy["stamp"], phases) in joint_phases
        elif topic == "camera/line":
            keep = _phase_of(p_noisy["stamp"] + dt, phases) in pixel_phases
        else:
            keep = True
        out.append((topic, log_ns, p_noisy if keep else p_clean))
    return out


def measure(seed: int, laps: int, *, pixel_sigma: float, joint_noise: float, pixel_phases: set[str],
            joint_phases: set[str], kinematics: str, scenario: dict) -> dict:
    """One solve: the distance's error and sigma (mm), dt (ms) and da (mrad) errors."""
    sc = dict(seed=seed, laps=laps, **scenario)
    noisy = simulate_line(LineScenario(pixel_sigma=pixel_sigma, joint_noise=joint_noise, **sc))
    everywhere = pixel_phases >= {"test_motion", "line_following"} and joint_phases >= set(PHASES)
    clean = noisy if everywhere else simulate_line(LineScenario(pixel_sigma=0.0, joint_noise=0.0, **sc))
    est = Estimator(EstimatorConfig(kinematics=kinematics))
    for topic, _, payload in composed_messages(noisy, clean, joint_phases, pixel_phases):
        est.add(topic, payload)
    estimate = est.solve()
    tr, h = noisy.truth, noisy.truth["height_m"]
    return {"seed": seed, "laps": laps, "line_detections": len(est.lines),
            "dist_err_mm": (estimate["scale_error"]["value"] - tr["scale_error"]) * h * 1e3,
            "dist_sigma_mm": estimate["scale_error"]["sigma"] * h * 1e3,
            "dt_err_ms": (estimate["time_offset"]["value"] - tr["time_offset"]) * 1e3,
            "da_err_mrad": (estimate["rotation_error"]["value"] - tr["rotation_error"]) * 1e3}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--laps", type=int, nargs="+", default=[2, 8, 32])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--pixel-sigma", type=float, default=3.0, help="line point noise (px; the default log: 0.3)")
    p.add_argument("--joint-noise", type=float, default=0.0, help="joint noise (rad; the default log: 2e-5)")
    p.add_argument("--pixel-phases", nargs="+", default=["test_motion", "line_following"],
                   choices=["test_motion", "line_following"])
    p.add_argument("--joint-phases", nargs="+", default=list(PHASES), choices=list(PHASES))
    p.add_argument("--kinematics", default="fixed", choices=["auto", "fixed", "offsets", "dh"])
    p.add_argument("--line-rows", type=int, default=30)
    p.add_argument("--json", default="benchmarks/results/long_log_drift.json")
    args = p.parse_args(argv)
    rows = []
    for laps in args.laps:
        per_seed = []
        for seed in args.seeds:
            t0 = time.perf_counter()
            per_seed.append(measure(seed, laps, pixel_sigma=args.pixel_sigma, joint_noise=args.joint_noise,
                                    pixel_phases=set(args.pixel_phases), joint_phases=set(args.joint_phases),
                                    kinematics=args.kinematics, scenario={"line_rows": args.line_rows}))
            print(json.dumps(per_seed[-1]), f"({time.perf_counter() - t0:.0f} s)", flush=True)
        d = np.array([r["dist_err_mm"] for r in per_seed])
        sigma = np.array([r["dist_sigma_mm"] for r in per_seed])
        rows.append({"laps": laps, "dist_err_mm": float(d.mean()),
                     "dist_err_se_mm": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else None,
                     "dist_sigma_mm": float(sigma.mean()), "per_seed": per_seed})
    print(f"\npixel {args.pixel_sigma:g} px in {' + '.join(args.pixel_phases)}, joints "
          f"{args.joint_noise:g} rad in {' + '.join(args.joint_phases)}, {len(args.seeds)} seeds")
    print("| laps | distance error, mean (mm) | its standard error (mm) | reported sigma (mm) |")
    print("|---|---|---|---|")
    for r in rows:
        se = "" if r["dist_err_se_mm"] is None else f"{r['dist_err_se_mm']:.4f}"
        print(f"| {r['laps']} | {r['dist_err_mm']:+.4f} | {se} | {r['dist_sigma_mm']:.4f} |")
    out = {"meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "argv": vars(args), "load": os.getloadavg()},
           "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
