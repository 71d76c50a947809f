"""The contract's batch command: solve each log on its own, in parallel, one Estimate file each.

``solve_joined`` solves several logs as one run instead (the files a service wrote: it starts a new
file every ``rotate_seconds`` and after its log child died, and its estimate is of all of them): their
messages merged in log-time order into one Estimator, one Estimate.

One log's failure never stops the others: a known error (EyesyncError), an internal one (any other
exception) or a solver process that died each give that log a one-line reason, and every other log
still gets its Estimate.

With ``log_estimates``, each log also gets ``<stem>.estimates.mcap`` for Foxglove: the final Estimate
with its Foxglove channels (service/foxglove.py) and the Estimates of the solves over growing prefixes
of the log (every tenth of its duration), so dt, dz, da and X can be plotted converging.
"""

from __future__ import annotations

import heapq
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, TextIO

from eyesync.factors.errors import EyesyncError
from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.service.foxglove import EstimateLogger
from eyesync.service.log import LogError, LogWriter, is_rosbag, read_log

log = logging.getLogger(__name__)

ESTIMATES_SUFFIX = ".estimates.mcap"
PREFIX_STEPS = 10  # solves over the first 1/10, 2/10, ... of a log's duration (the last one is the log)


def estimator_from_log(path: str | Path, config: EstimatorConfig | None = None,
                       on_problem: Callable[[str], None] | None = None, bag=None) -> Estimator:
    """An Estimator fed every message of the log, in log-time order, as the live service would be.

    ``on_problem`` gets a one-line reason for each unreadable part of the log (a corrupt chunk is
    skipped, the rest used); by default they are logged as warnings. A ROS 2 bag (a rosbag2 folder or
    file) is read as contract messages with ``bag``, a ``service.rosbag_input.BagOptions``.
    """
    est = Estimator(config)
    if is_rosbag(path):
        from eyesync.service.rosbag_input import bag_messages  # rosbags loads here (~25 ms), for bags only

        est.add_all(bag_messages(path, bag, on_problem))
        return est
    est.add_all((rec.topic, rec.data) for rec in read_log(path, on_problem=on_problem))
    return est


def estimator_from_logs(paths: list[str | Path], config: EstimatorConfig | None = None,
                        on_problem: Callable[[str, str], None] | None = None) -> Estimator:
    """One Estimator fed the messages of several logs of one run, merged in log-time order.

    The order is the one the service took them in (log times are its worker's), whatever the order of
    ``paths``; a message that is in two files (re-sent to a restarted log child) is a duplicate and
    counted as one. ``on_problem(path, reason)`` gets each unreadable part (skipped, as in one log).
    """
    est = Estimator(config)
    streams = []
    for p in paths:
        report = (lambda why, p=str(p): on_problem(p, why)) if on_problem is not None else None
        streams.append(read_log(p, on_problem=report))  # raises LogError at once for an unreadable file
    est.add_all((rec.topic, rec.data) for rec in heapq.merge(*streams, key=lambda rec: rec.log_time_ns))
    return est


def _checked_solve(est: Estimator, path: str | Path) -> dict:
    """``est.solve()``, with the reason named after ``path`` when the data cannot give an Estimate."""
    if est.setup is None:
        refused = [(kind[len("setup/"):], why) for kind, why in est.rejections.as_dict()["examples"].items()
                   if kind.startswith("setup/")]
        if refused:
            raise EyesyncError(f"{path}: its Setup was refused ({refused[0][0]}): {refused[0][1]}")
        raise EyesyncError(f"{path}: no valid Setup in the log (neither a 'setup' message nor a 'setup' metadata record)")
    if not est.targets and not est.lines and not est.poses.targets:
        raise EyesyncError(f"{path}: no valid camera detections in the log")
    return est.solve()


def solve_log(path: str | Path, config: EstimatorConfig | None = None,
              on_problem: Callable[[str], None] | None = None, bag=None) -> dict:
    """The final Estimate of one log or ROS 2 bag (raises EyesyncError, naming it, when it cannot be used)."""
    return _checked_solve(estimator_from_log(path, config, on_problem, bag), path)


@dataclass
class LogResult:
    """What became of one log.

    Attributes
    ----------
    path : str
        The log.
    out : str or None
        The Estimate file written, ``None`` if the log failed.
    error : str or None
        Why it failed: one line that starts with the log's path.
    seconds : float
        Wall time of its solve.
    warnings : list of str
        One line each (without the path) for the parts of the log that could not be read and were
        skipped, e.g. a corrupt chunk.
    """

    path: str
    out: str | None
    error: str | None
    seconds: float
    warnings: list[str] = field(default_factory=list)


def estimates_over_time(path: str | Path, final: dict, config: EstimatorConfig | None = None,
                        steps: int = PREFIX_STEPS) -> list[tuple[int, dict]]:
    """``(log time ns, Estimate)`` of the solves over the log up to each ``k / steps`` of its duration.

    ``k = 1 .. steps - 1``, then ``final`` (``solve_log``'s Estimate of the whole log) at the log's last
    message. One Estimator is fed the log in order and solved at each cut: ``steps - 1`` solves on
    growing data, about ``steps / 2`` times the final solve when a solve's time grows with its data.
    A cut the data do not solve yet (no Setup, no camera data, a singular system) gives no Estimate:
    the plot starts later. A ROS 2 bag has no log times here: ``final`` alone, at its stamp.
    """
    records = [] if is_rosbag(path) else list(read_log(path, on_problem=lambda why: None))  # reported already
    return _estimates_over_records(records, final, config, steps, str(path))


def _merged_records(paths: list[str | Path]) -> list:
    """The records of ``paths`` merged in log-time order (unreadable parts skipped: reported already)."""
    return list(heapq.merge(*(read_log(p, on_problem=lambda why: None) for p in paths),
                            key=lambda rec: rec.log_time_ns))


def _estimates_over_records(records: list, final: dict, config: EstimatorConfig | None, steps: int,
                            label: str) -> list[tuple[int, dict]]:
    if not records:
        return [(max(int(round(float(final.get("stamp", 0.0)) * 1e9)), 0), final)]
    t_first, t_last = records[0].log_time_ns, records[-1].log_time_ns
    est, i, out = Estimator(config), 0, []
    for k in range(1, steps):
        until = t_first + (t_last - t_first) * k // steps
        while i < len(records) and records[i].log_time_ns <= until:
            est.add(records[i].topic, records[i].data)
            i += 1
        if est.setup is None or not (est.targets or est.lines or est.poses.targets):
            continue
        try:
            out.append((until, est.solve()))
        except Exception:  # noqa: BLE001 - too little data yet for this cut: no point in the plot, not a failure
            log.debug("%s: no solve of the first %d/%d", label, k, steps, exc_info=True)
    return out + [(t_last, final)]


def write_estimates_log(out: Path, estimates: list[tuple[int, dict]]) -> None:
    """An MCAP file of ``(log time ns, Estimate)``: channel ``estimate`` and its Foxglove channels."""
    tmp = out.with_name(out.name + ".tmp")
    every = EstimateLogger(0.0)
    with LogWriter(tmp) as writer:
        for t_ns, estimate in estimates:
            for topic, data, t in every.offer(estimate, json.dumps(estimate).encode(), t_ns):
                writer.write(topic, data, t)
    tmp.replace(out)


def _solve_one(path: str, out_dir: str, config: EstimatorConfig | None, bag=None,
               log_estimates: bool = False) -> LogResult:
    t0 = time.perf_counter()
    out = Path(out_dir) / (Path(path).stem + ".json")
    writing = out
    warnings: list[str] = []
    try:
        estimate = solve_log(path, config, on_problem=warnings.append, bag=bag)
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(estimate, indent=1))
        tmp.replace(out)  # never leave a half-written Estimate behind
        if log_estimates:
            writing = out.with_name(Path(path).stem + ESTIMATES_SUFFIX)
            try:
                write_estimates_log(writing, estimates_over_time(path, estimate, config))
            except LogError as err:  # the reason names the file; the line starts with the log's
                raise EyesyncError(f"{path}: {err}") from None
    except EyesyncError as err:
        return LogResult(path, None, str(err), time.perf_counter() - t0, warnings)
    except OSError as err:
        return LogResult(path, None, f"{path}: cannot write {writing}: {err.strerror or err}",
                         time.perf_counter() - t0, warnings)
    except Exception as err:  # a bug met by this log must not cost the others their Estimates
        log.debug("%s: internal error", path, exc_info=True)
        return LogResult(path, None, f"{path}: internal error: {type(err).__name__}: {err}", time.perf_counter() - t0,
                         warnings)
    return LogResult(path, str(out), None, time.perf_counter() - t0, warnings)


def _solve_in_processes(todo: list[str], out_dir: str, jobs: int, config: EstimatorConfig | None,
                        report: Callable[[LogResult], None], bag=None, log_estimates: bool = False) -> None:
    from concurrent.futures import ProcessPoolExecutor, as_completed  # here: one log needs no pool
    from concurrent.futures.process import BrokenProcessPool

    left: list[str] = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(_solve_one, p, out_dir, config, bag, log_estimates): p for p in todo}
        for f in as_completed(futures):
            try:
                report(f.result())
            except BrokenProcessPool:
                left.append(futures[f])
    # A solver process that died (killed, out of memory, a crash in native code) breaks the whole pool:
    # the logs it left are solved again, a process each, so that only the one that kills its process fails.
    for p in left:
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=1) as pool:
            try:
                report(pool.submit(_solve_one, p, out_dir, config, bag, log_estimates).result())
            except BrokenProcessPool:
                report(LogResult(p, None, f"{p}: internal error: its solver process died (killed, or out of memory?)",
                                 time.perf_counter() - t0))


def solve_logs(paths: list[str], out_dir: str, jobs: int | None = None, config: EstimatorConfig | None = None,
               progress: TextIO | None = sys.stderr, bag=None, log_estimates: bool = False) -> list[LogResult]:
    """Solve every log into ``out_dir/<stem>.json``; failures are returned, not raised.

    A path may be a ROS 2 bag, read with ``bag`` (``service.rosbag_input.BagOptions``).
    ``log_estimates``: also ``out_dir/<stem>.estimates.mcap`` (``write_estimates_log``), the final
    Estimate and those of growing prefixes of the log (``estimates_over_time``).

    Logs run in parallel processes (at most one per core). ``progress`` gets a line per finished log
    (for a failed one the reason, the log's path once) and a line per part of a log that was skipped;
    it is the one place a failure is reported.
    """
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    stems: dict[str, str] = {}
    results: list[LogResult] = []
    todo = []

    def report(r: LogResult):
        results.append(r)
        if progress is not None:
            done = f"[{len(results)}/{len(paths)}]"
            if r.error is None:
                print(f"{done} {r.path} ({r.seconds:.2f} s) -> {r.out}", file=progress, flush=True)
            else:
                print(f"{done} FAILED ({r.seconds:.2f} s) {r.error}", file=progress, flush=True)
            for why in r.warnings:
                print(f"    {r.path}: {why}", file=progress, flush=True)

    inputs = [p for p in paths if not Path(p).name.endswith(ESTIMATES_SUFFIX)]
    for p in paths:
        if p not in inputs and progress is not None:  # e.g. `eyesync solve out/*.mcap` after --log-estimates
            print(f"skipped {p}: an estimates log written by --log-estimates, not input data", file=progress,
                  flush=True)
    if paths and not inputs:
        raise EyesyncError("nothing to solve: every path given is an estimates log written by --log-estimates")
    paths = inputs
    for p in paths:
        stem = Path(p).stem
        if stem in stems:
            report(LogResult(p, None, f"{p}: same file stem as {stems[stem]}: its Estimate would overwrite", 0.0))
        else:
            stems[stem] = p
            todo.append(p)
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo) or 1))
    if jobs == 1:
        for p in todo:
            report(_solve_one(p, out_dir, config, bag, log_estimates))
    else:
        _solve_in_processes(todo, out_dir, jobs, config, report, bag, log_estimates)
    return results


def solve_joined(paths: list[str], out_dir: str, name: str, config: EstimatorConfig | None = None,
                 progress: TextIO | None = sys.stderr, log_estimates: bool = False) -> LogResult:
    """Solve the logs of one run together into ``out_dir/<name>.json`` (``estimator_from_logs``).

    For the files a service wrote into its log folder: its estimate is of all of them (it replays them on
    restart), and so is this one. ROS 2 bags are refused (solve each on its own). A failure is returned,
    not raised, as ``solve_logs`` does; ``progress`` gets one line for it and one per skipped part.
    """
    t0 = time.perf_counter()
    paths = [p for p in paths if not Path(p).name.endswith(ESTIMATES_SUFFIX)]  # written by --log-estimates
    label = f"the {len(paths)} logs joined"
    out = Path(out_dir) / f"{name}.json"
    warnings: list[str] = []
    writing = out
    try:
        if not paths:
            raise EyesyncError("nothing to solve: no logs given to join")
        bags = [p for p in paths if is_rosbag(p)]
        if bags:
            raise EyesyncError(f"{bags[0]}: a ROS 2 bag cannot be joined with other logs (solve it on its own)")
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        est = estimator_from_logs(paths, config, on_problem=lambda p, why: warnings.append(f"{p}: {why}"))
        estimate = _checked_solve(est, label)
        del est
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(estimate, indent=1))
        tmp.replace(out)
        if log_estimates:
            writing = out.with_name(name + ESTIMATES_SUFFIX)
            write_estimates_log(writing, _estimates_over_records(_merged_records(paths), estimate, config,
                                                                 PREFIX_STEPS, label))
        result = LogResult(label, str(out), None, time.perf_counter() - t0, warnings)
    except EyesyncError as err:
        result = LogResult(label, None, str(err), time.perf_counter() - t0, warnings)
    except OSError as err:
        result = LogResult(label, None, f"{label}: cannot write {writing}: {err.strerror or err}",
                           time.perf_counter() - t0, warnings)
    except Exception as err:  # noqa: BLE001 - one line, as solve_logs gives a log's internal error
        log.debug("%s: internal error", label, exc_info=True)
        result = LogResult(label, None, f"{label}: internal error: {type(err).__name__}: {err}",
                           time.perf_counter() - t0, warnings)
    if progress is not None:
        if result.error is None:
            print(f"{label} ({result.seconds:.2f} s) -> {result.out}", file=progress, flush=True)
        else:
            print(f"FAILED ({result.seconds:.2f} s) {result.error}", file=progress, flush=True)
        for why in warnings:
            print(f"    {why}", file=progress, flush=True)
    return result
