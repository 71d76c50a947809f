"""Accuracy and speed of the simulated cell's detectors against the simulator's truth.

For each supersampling factor a :class:`clients.sim_cell.scene.SimCell` is built
(default config otherwise: 348 x 260 px, the Table-1 camera scaled by 1/4), and

- at ``--board-views`` board configurations (``SimCell.board_views``) the board
  image is rendered and ``detect_board``'s corners (both methods: "subpix",
  findChessboardCorners + cornerSubPix; "sb", findChessboardCornersSB) compared
  with ``true_corner_pixels`` (the true camera's projection of the corners);
- at ``--line-views`` line configurations (``SimCell.line_views``, camera
  straight down 0.25 m above the nominal plane) the line image is rendered and
  ``detect_line``'s centres on every 4th row compared with ``true_line_pixels``
  (where the cable's centreline crosses those rows), along u.

It reports RMS / max / mean pixel errors, the detection rate, and the wall time
per frame of rendering (PyBullet TinyRenderer) and of each detector.

    python benchmarks/detector_accuracy.py [--board-views 20] [--line-views 20] [--supersample 1 2]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # small matrices: BLAS threads make them slower

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

# Imported after the path set-up just above (benchmarks/ and the repository root).
from provenance import git_describe, run_meta, write_json

from eyesync.clients.sim_cell.detectors import detect_board, detect_line
from eyesync.clients.sim_cell.scene import CellConfig, SimCell

DEFAULT_JSON = "benchmarks/results/detector_accuracy.json"
ROW_STEP = 4
METHODS = ("subpix", "sb")  # detect_board's: findChessboardCorners + cornerSubPix, findChessboardCornersSB


def _stats(err: np.ndarray, norm_axis: int | None) -> dict:
    """RMS (of the 2-D error norm when ``norm_axis`` is given), max |component| and mean, px."""
    if err.size == 0:
        return {"rms_px": None, "max_px": None, "mean_px": None, "n": 0}
    sq = np.sum(err**2, axis=norm_axis) if norm_axis is not None else err**2
    mean = err.mean(axis=0)
    return {"rms_px": float(np.sqrt(np.mean(sq))), "max_px": float(np.abs(err).max()),
            "mean_px": mean.tolist() if np.ndim(mean) else float(mean), "n": len(err)}


def _times_ms(t: list[float]) -> dict:
    a = 1e3 * np.asarray(t)
    return {"median": float(np.median(a)), "mean": float(a.mean()), "max": float(a.max())}


def run_one(supersample: int, n_board: int, n_line: int, seed: int) -> dict:
    """Board and line figures of one cell."""
    rng_board, rng_line = np.random.default_rng(seed).spawn(2)
    t0 = time.perf_counter()
    with SimCell(CellConfig(supersample=supersample)) as cell:
        build_s = time.perf_counter() - t0
        render_b = []
        board_err, detect_b, missed = {m: [] for m in METHODS}, {m: [] for m in METHODS}, dict.fromkeys(METHODS, 0)
        for q in cell.board_views(n_board, rng_board):
            t = time.perf_counter()
            image = cell.render(q, line_camera=False)
            render_b.append(time.perf_counter() - t)
            for method in METHODS:
                t = time.perf_counter()
                found = detect_board(image, cell.pattern_size, cell.square, method=method)
                detect_b[method].append(time.perf_counter() - t)
                if found is None:
                    missed[method] += 1
                    continue
                board_err[method].append(found[0] - cell.true_corner_pixels(q))
        line_err, render_l, detect_l, n_rows, n_found = [], [], [], 0, 0
        rows = np.arange(ROW_STEP, cell.camera.height - ROW_STEP, ROW_STEP)
        for q in cell.line_views(n_line, rng_line):
            t = time.perf_counter()
            image = cell.render(q, line_camera=True)
            render_l.append(time.perf_counter() - t)
            t = time.perf_counter()
            uv = detect_line(image, rows)
            detect_l.append(time.perf_counter() - t)
            truth = cell.true_line_pixels(q, rows)
            common = np.intersect1d(uv[:, 1], truth[:, 1])
            n_rows += len(truth)
            n_found += len(common)
            line_err.append(uv[np.isin(uv[:, 1], common), 0] - truth[np.isin(truth[:, 1], common), 0])
        size = [cell.camera.width, cell.camera.height]
    board = {"views": n_board, "render_ms": _times_ms(render_b)}
    for method in METHODS:
        board[method] = _stats(np.concatenate(board_err[method]) if board_err[method] else np.zeros((0, 2)), 1)
        board[method].update(detected=n_board - missed[method], detect_ms=_times_ms(detect_b[method]))
    line = _stats(np.concatenate(line_err) if line_err else np.zeros(0), norm_axis=None)
    line.update(views=n_line, rows_crossed=n_rows, rows_detected=n_found, rows_per_frame=len(rows),
                render_ms=_times_ms(render_l), detect_ms=_times_ms(detect_l))
    return {"supersample": supersample, "image_size": size, "render_size": [supersample * s for s in size],
            "build_s": build_s, "board": board, "line": line}


def report(results: list[dict]) -> str:
    lines = [("| supersample | render ms board / line | corners subpix RMS / max px, detect ms "
              "| corners SB RMS / max px, detect ms | line RMS / max px, detect ms |"), "|---|---|---|---|---|"]
    for r in results:
        b, ln = r["board"], r["line"]
        corners = [f"{b[m]['rms_px']:.3f} / {b[m]['max_px']:.3f} ({b[m]['detected']}/{b['views']} found), "
                   f"{b[m]['detect_ms']['median']:.1f}" for m in METHODS]
        lines.append(f"| {r['supersample']} ({r['render_size'][0]}x{r['render_size'][1]}) "
                     f"| {b['render_ms']['median']:.1f} / {ln['render_ms']['median']:.1f} "
                     f"| {corners[0]} | {corners[1]} "
                     f"| {ln['rms_px']:.3f} / {ln['max_px']:.3f} ({ln['rows_detected']}/{ln['rows_crossed']} rows), "
                     f"{ln['detect_ms']['median']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, write the JSON, print a table; returns the JSON dict."""
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--board-views", type=int, default=20)
    p.add_argument("--line-views", type=int, default=20)
    p.add_argument("--supersample", type=int, nargs="+", default=[1, 2])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=REPO / DEFAULT_JSON)
    args = p.parse_args(argv)
    git = git_describe()
    t0 = time.perf_counter()
    results = [run_one(k, args.board_views, args.line_views, args.seed) for k in args.supersample]
    meta = run_meta("detector_accuracy.py", argv, git, time.perf_counter() - t0,
                    notes="line errors along u on every 4th row; board errors are 2-D norms; times are wall clock, "
                          "one process, on a machine shared with others (about 20 % run to run)")
    out = {"meta": meta, "results": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, out)
    print(report(results))
    return out


if __name__ == "__main__":
    main()
