"""How ``eyesync solve`` scales with log length: three-phase logs of 1 to 10 minutes.

Each log is the three-phase scenario with the line following repeated back and
forth (``LineScenario.laps``); a 10-minute log holds about 150k joint states and
30k line detections of 30 points. The script writes each log, then times
reading + validating it and solving it (what ``eyesync solve`` spends besides
interpreter start), and prints the estimates' errors.

    python benchmarks/long_log.py [--minutes 1 3 10] [--kinematics auto] [--seeds 7] [--json OUT]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads only slow them down

import argparse
import json
import tempfile
import time
from pathlib import Path

from eyesync.clients.simfiles import write_simulation
from eyesync.service.batch import estimator_from_log
from eyesync.service.estimator import EstimatorConfig
from eyesync.simdata.line import LineScenario, simulate_line

SECONDS_PER_LAP = 1.87  # one 1-m pass at 0.7 m/s with its ramps (measured: 320 laps ~ 599 s)


def measure(minutes: float, tmp: Path, seed: int = 7, kinematics: str = "auto") -> dict:
    laps = max(1, int(round(minutes * 60 / SECONDS_PER_LAP)))
    sim = simulate_line(LineScenario(seed=seed, laps=laps))
    log = write_simulation(sim, tmp / f"long{minutes:g}.mcap")[0]
    t0, c0 = time.perf_counter(), time.process_time()
    est = estimator_from_log(log, EstimatorConfig(kinematics=kinematics))
    read_s, read_cpu = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    estimate = est.solve()
    solve_s, solve_cpu = time.perf_counter() - t0, time.process_time() - c0
    tr = sim.truth
    err = {k: (estimate[k]["value"] - tr[k]) if estimate[k]["value"] is not None else None
           for k in ("time_offset", "scale_error", "rotation_error")}
    return {
        "minutes": minutes, "laps": laps, "joint_states": len(est.joints), "line_detections": len(est.lines),
        "log_mb": log.stat().st_size / 1e6, "read_validate_s": read_s, "solve_s": solve_s,
        "total_s": read_s + solve_s, "solver": estimate["stats"]["solver"],
        # CPU seconds of this process: on a shared machine the wall times above include others' work.
        "read_cpu_s": read_cpu, "solve_cpu_s": solve_cpu, "total_cpu_s": read_cpu + solve_cpu,
        "dt_err_ms": err["time_offset"] * 1e3, "dt_sigma_ms": estimate["time_offset"]["sigma"] * 1e3,
        "dist_err_mm": err["scale_error"] * tr["height_m"] * 1e3,
        "dist_sigma_mm": estimate["scale_error"]["sigma"] * tr["height_m"] * 1e3,
        "da_err_mrad": err["rotation_error"] * 1e3, "da_sigma_mrad": estimate["rotation_error"]["sigma"] * 1e3,
        "kinematic_model": estimate["kinematics"]["model"].get("kind"),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, nargs="+", default=[1, 3, 10])
    p.add_argument("--kinematics", default="auto", choices=["auto", "dh", "offsets", "fixed"])
    p.add_argument("--seeds", type=int, nargs="+", default=[7], help="one log per seed and length")
    p.add_argument("--json", default="benchmarks/results/long_log.json")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for m, seed in ((m, s) for m in args.minutes for s in args.seeds):
            rows.append(dict(measure(m, Path(tmp), seed=seed, kinematics=args.kinematics), seed=seed))
            r = rows[-1]
            print(f"{m:g} min, seed {seed}: {r['joint_states']} joint states, {r['line_detections']} line detections, "
                  f"read {r['read_validate_s']:.1f} s + solve {r['solve_s']:.1f} s = {r['total_s']:.1f} s "
                  f"(CPU {r['read_cpu_s']:.1f} + {r['solve_cpu_s']:.1f} = {r['total_cpu_s']:.1f} s)", flush=True)
    print(f"\nkinematics {args.kinematics}; errors with the reported sigma in brackets")
    print("| minutes | seed | joint states | line detections | read + validate (s) | solve (s) | total (s) | dt err (ms) "
          "| distance err (mm) | da err (mrad) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['minutes']:g} | {r['seed']} | {r['joint_states']} | {r['line_detections']} | "
              f"{r['read_validate_s']:.1f} | {r['solve_s']:.1f} | {r['total_s']:.1f} | "
              f"{r['dt_err_ms']:+.4f} ({r['dt_sigma_ms']:.4f}) | {r['dist_err_mm']:+.3f} ({r['dist_sigma_mm']:.3f}) | "
              f"{r['da_err_mrad']:+.3f} ({r['da_sigma_mrad']:.3f}) |")
    out = {"meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(),
                    "load": os.getloadavg()}, "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
