"""Batch solve time of board logs, and the solver choice behind it.

Measures, for simulated board logs of 5-40 views (Table-2 robot, 0.5 px):
reading + validating the log, building the graph, the LM solve (GTSAM's, with
multifrontal QR: ``service.solver.levenberg_marquardt``), the marginals,
the whole ``solve_log`` call, and ``eyesync solve LOG --out DIR`` as a whole process (interpreter, imports,
reading, solve, writing: the figure a user waits for; wall and the child's CPU seconds, CPU being the
steadier figure on a shared machine), split into its imports, its ``main`` and the interpreter's start and
exit; beside it a process that only imports what ``eyesync solve`` imports, one that imports only the
third-party floor (gtsam, scipy.linalg, OpenCV) and a bare interpreter. On the same graph it also runs
GTSAM's LM with its default Cholesky, which fails on some near-degenerate board problems.

The processes run as an installed package does: with its modules' byte code cached. One unmeasured run
first writes it (``PYTHONDONTWRITEBYTECODE`` is left out of the children's environment: set, every
process compiles eyesync's ~50 modules from source, ~0.16 s) and fills numba's cache where a kernel
was never compiled. ``--tree DIR`` times the processes of another checkout of the repository instead
(e.g. ``git worktree add /tmp/base <commit>``: a before/after pair on one machine; in-process figures
stay this checkout's).

    python benchmarks/solve_time.py [--views 5 10 20 40] [--repeats 3] [--process-repeats 3] [--tree DIR] [--json OUT]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI does: small matrices, no BLAS threads

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

from provenance import git_describe, run_meta, write_json  # noqa: E402
from eyesync.clients.simfiles import write_simulation  # noqa: E402
from eyesync.service.batch import estimator_from_log, solve_log  # noqa: E402
from eyesync.service.graph import build_board_problem  # noqa: E402
from eyesync.service.solver import levenberg_marquardt, marginals  # noqa: E402
from eyesync.simdata.board import BoardScenario, simulate_board  # noqa: E402

# The child's own split: imports, then main(); the rest of its wall time is the interpreter's start and exit.
CHILD = ("import json, sys, time; t0 = time.perf_counter(); from eyesync.clients.cli import main; "
         "import eyesync.service.batch; t1 = time.perf_counter(); rc = main(sys.argv[1:]); t2 = time.perf_counter(); "
         "print(json.dumps({'imports_s': t1 - t0, 'main_s': t2 - t1}), file=sys.stderr); sys.exit(rc)")
FLOOR = "import gtsam, scipy.linalg, cv2"  # what no eyesync change removes from a board solve's start


def gtsam_lm(graph, values, qr: bool) -> tuple[float, float | str]:
    params = gtsam.LevenbergMarquardtParams()
    if qr:
        params.setLinearSolverType("MULTIFRONTAL_QR")
    t0 = time.perf_counter()
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as err:
        return time.perf_counter() - t0, f"failed: {str(err).strip().splitlines()[0]}"
    return time.perf_counter() - t0, graph.error(result)


def child_env(tree: Path | None) -> dict:
    """The children's environment: one BLAS thread, byte code cached (as installed), ``tree``'s eyesync first."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["OPENBLAS_NUM_THREADS"] = "1"
    if tree is not None:  # a folder named eyesync that is the checkout: found before the installed one
        link = Path(tempfile.mkdtemp(prefix="eyesync-tree-")) / "eyesync"
        link.symlink_to(tree.resolve(), target_is_directory=True)
        env["PYTHONPATH"] = os.pathsep.join([str(link.parent)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def run_process(args: list[str], env: dict) -> tuple[float, float, str]:
    """Wall and CPU (user + sys) seconds of ``python args`` as a child process, and its stderr."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600, env=env)
    wall = time.perf_counter() - t0
    if done.returncode:
        raise RuntimeError(f"python {' '.join(args)} failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), done.stderr


def _median(runs: list[tuple[float, float, str]]) -> tuple[float, float]:
    return float(np.median([w for w, _, _ in runs])), float(np.median([c for _, c, _ in runs]))


def measure_process(log: Path, repeats: int, tmp: Path, tree: Path | None = None) -> dict:
    """``eyesync solve`` as a whole process (and its split), and the processes it is compared with.

    One unmeasured run first: it writes the byte code and fills numba's on-disk cache where the kernels
    were never compiled (a fresh checkout compiles them once, ~20 s CPU).
    """
    env = child_env(tree)
    solve_args = ["solve", str(log), "--out", str(tmp / "out"), "--quiet"]
    run_process(["-m", "eyesync.clients.cli", *solve_args], env)
    solve = [run_process(["-m", "eyesync.clients.cli", *solve_args], env) for _ in range(repeats)]
    split = []
    for _ in range(repeats):
        wall, cpu, err = run_process(["-c", CHILD, *solve_args], env)
        inner = json.loads(err.strip().splitlines()[-1])
        split.append({"wall_s": wall, "imports_s": inner["imports_s"], "main_s": inner["main_s"],
                      "start_and_exit_s": wall - inner["imports_s"] - inner["main_s"]})
    imports = [run_process(["-c", "import eyesync.clients.cli, eyesync.service.batch"], env) for _ in range(repeats)]
    floor = [run_process(["-c", FLOOR], env) for _ in range(repeats)]
    bare = [run_process(["-c", "pass"], env) for _ in range(repeats)]
    (wall, cpu), (imp_w, imp_c), (fl_w, fl_c), (bare_w, _) = (_median(r) for r in (solve, imports, floor, bare))
    return {"process_s": wall, "process_cpu_s": cpu,
            "process_s_all": [w for w, _, _ in solve], "process_cpu_s_all": [c for _, c, _ in solve],
            "process_split": {k: float(np.median([x[k] for x in split])) for k in split[0]},
            "imports_s": imp_w, "imports_cpu_s": imp_c, "floor_imports_s": fl_w, "floor_imports_cpu_s": fl_c,
            "bare_interpreter_s": bare_w, "tree": "this checkout" if tree is None else str(tree)}


def measure(views: int, repeats: int, process_repeats: int, tmp: Path, tree: Path | None = None) -> dict:
    log = write_simulation(simulate_board(BoardScenario(robot="table2", n_views=views, seed=views)),
                           tmp / f"board{views}.mcap")[0]
    process = measure_process(log, process_repeats, tmp, tree) if process_repeats else {}
    solve_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve_log(log)
        solve_s.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    est = estimator_from_log(log)
    read_s = time.perf_counter() - t0
    spec = est.spec()
    t0 = time.perf_counter()
    problem = build_board_problem(spec, est.board_views()[0])
    build_s = time.perf_counter() - t0
    values, info = levenberg_marquardt(problem.graph, problem.values)
    t0 = time.perf_counter()
    marginals(problem.graph, values)
    marg_s = time.perf_counter() - t0
    chol_s, chol_err = gtsam_lm(problem.graph, problem.values, qr=False)
    qr_s, qr_err = gtsam_lm(problem.graph, problem.values, qr=True)
    return {
        "views": views, **process, "solve_log_first_s": solve_s[0], "solve_log_s": float(np.median(solve_s)),
        "read_validate_s": read_s, "build_s": build_s,
        "eyesync_lm_s": info.seconds, "eyesync_lm_iterations": info.iterations, "eyesync_lm_error": info.final_error,
        "marginals_s": marg_s, "gtsam_lm_cholesky_s": chol_s, "gtsam_lm_cholesky_error": chol_err,
        "gtsam_lm_qr_s": qr_s, "gtsam_lm_qr_error": qr_err,
    }


def main(argv=None) -> dict:
    t0 = time.perf_counter()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, nargs="+", default=[5, 10, 20, 40])
    p.add_argument("--repeats", type=int, default=3, help="solve_log calls in this process")
    p.add_argument("--process-repeats", type=int, default=3, help="eyesync solve processes (0: none)")
    p.add_argument("--tree", type=Path, default=None,
                   help="time the processes of this checkout of the repository instead (a before/after pair)")
    p.add_argument("--json", type=Path, default=Path("benchmarks/results/solve_time.json"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = [measure(v, args.repeats, args.process_repeats, Path(tmp), args.tree) for v in args.views]
    print("| views | eyesync solve process (s, wall / CPU) | imports only (wall / CPU) | solve_log first / median (s) "
          "| read+validate | build | LM (QR, used) | marginals | GTSAM LM Cholesky | GTSAM LM QR again |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        chol = f"{r['gtsam_lm_cholesky_s']:.3f}" + ("" if isinstance(r["gtsam_lm_cholesky_error"], float) else " (failed)")
        qr = f"{r['gtsam_lm_qr_s']:.3f}" + ("" if isinstance(r["gtsam_lm_qr_error"], float) else " (failed)")
        proc = (f"{r['process_s']:.2f} / {r['process_cpu_s']:.2f} | {r['imports_s']:.2f} / {r['imports_cpu_s']:.2f}"
                if "process_s" in r else "- | -")
        print(f"| {r['views']} | {proc} | {r['solve_log_first_s']:.3f} / {r['solve_log_s']:.3f} | "
              f"{r['read_validate_s']:.3f} | {r['build_s']:.3f} | "
              f"{r['eyesync_lm_s']:.3f} ({r['eyesync_lm_iterations']} it) | {r['marginals_s']:.3f} | {chol} | {qr} |")
    if any("process_s" in r for r in rows):
        print(f"\nThe process ({rows[0]['tree']}), medians (s): | views | wall, each run | imports | main "
              "(read, solve, write) | interpreter start + exit | gtsam + scipy.linalg + cv2 alone | bare python |")
        for r in rows:
            if "process_s" in r:
                sp = r["process_split"]
                print(f"| {r['views']} | {', '.join(f'{w:.2f}' for w in r['process_s_all'])} | {sp['imports_s']:.3f} | "
                      f"{sp['main_s']:.3f} | {sp['start_and_exit_s']:.3f} | {r['floor_imports_s']:.3f} | "
                      f"{r['bare_interpreter_s']:.3f} |")
    out = {"meta": run_meta("solve_time.py", sys.argv[1:] if argv is None else list(argv), git_describe(),
                            round(time.perf_counter() - t0, 1)), "rows": rows}
    write_json(args.json, out)
    print(f"wrote {args.json}")
    return out


if __name__ == "__main__":
    main()
