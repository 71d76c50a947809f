"""The contract's batch command: solve each log on its own, in parallel, one Estimate file each."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from factors.errors import EyesyncError
from service.estimator import Estimator, EstimatorConfig
from service.log import read_log

log = logging.getLogger(__name__)


def estimator_from_log(path: str | Path, config: EstimatorConfig | None = None) -> Estimator:
    """An Estimator fed every message of the log, in log-time order, as the live service would be."""
    est = Estimator(config)
    for rec in read_log(path):
        est.add(rec.topic, rec.data)
    return est


def solve_log(path: str | Path, config: EstimatorConfig | None = None) -> dict:
    """The final Estimate of one log (raises EyesyncError when the log cannot be used)."""
    est = estimator_from_log(path, config)
    if est.setup is None:
        raise EyesyncError("no valid Setup in the log (neither a 'setup' message nor a 'setup' metadata record)")
    if not est.targets and not est.lines:
        raise EyesyncError("no valid camera detections in the log")
    return est.solve()


@dataclass
class LogResult:
    path: str
    out: str | None
    error: str | None
    seconds: float


def _solve_one(path: str, out_dir: str, config: EstimatorConfig | None) -> LogResult:
    t0 = time.perf_counter()
    out = Path(out_dir) / (Path(path).stem + ".json")
    try:
        estimate = solve_log(path, config)
    except EyesyncError as err:
        return LogResult(path, None, str(err), time.perf_counter() - t0)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(estimate, indent=1))
    tmp.replace(out)  # never leave a half-written Estimate behind
    return LogResult(path, str(out), None, time.perf_counter() - t0)


def solve_logs(paths: list[str], out_dir: str, jobs: int | None = None, config: EstimatorConfig | None = None,
               progress: TextIO | None = sys.stderr) -> list[LogResult]:
    """Solve every log into ``out_dir/<stem>.json``; failures are returned, not raised.

    Logs run in parallel processes (at most one per core); ``progress`` gets a
    line per finished log and one-line reasons for the logs that failed.
    """
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    stems: dict[str, str] = {}
    results: list[LogResult] = []
    todo = []
    for p in paths:
        stem = Path(p).stem
        if stem in stems:
            results.append(LogResult(p, None, f"same file stem as {stems[stem]}: its Estimate would overwrite", 0.0))
        else:
            stems[stem] = p
            todo.append(p)
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo) or 1))

    def report(r: LogResult):
        results.append(r)
        if progress is not None:
            done = len(results)
            status = f"-> {r.out}" if r.error is None else f"FAILED: {r.error}"
            print(f"[{done}/{len(paths)}] {r.path} ({r.seconds:.2f} s) {status}", file=progress, flush=True)

    if jobs == 1:
        for p in todo:
            report(_solve_one(p, out_dir, config))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_solve_one, p, out_dir, config) for p in todo]
            for f in as_completed(futures):
                report(f.result())
    return results
