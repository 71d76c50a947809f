"""``eyesync serve``: the long-running service beside one robot.

Zenoh callbacks only enqueue the raw payload (they must return at once: GTSAM
and numpy hold the GIL while solving, shared/NOTES.md); one worker thread
validates each message through the same ``Estimator.add`` the batch solve
uses, appends the accepted ones to the MCAP log, and re-estimates when camera
data arrived, at most every ``min_period`` s. The latest Estimate is published
on ``estimate`` and answers ``get`` there; ``status`` answers with counts,
rejections and latencies. On start, the logs already in ``log_dir`` are
replayed, so a restarted service resumes where it stopped.

This version re-solves the whole problem (warm data, cold start) on each
update; see docs/service.md for what is still to come (iSAM2, summarizing old
data).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from factors.errors import EyesyncError
from service.estimator import Estimator, EstimatorConfig
from service.log import LogWriter, read_log
from service.zenoh_io import DEFAULT_PREFIX, INPUT_TOPICS, ZenohOptions, check_id, key

log = logging.getLogger(__name__)


@dataclass
class ServiceConfig:
    robot: str
    prefix: str = DEFAULT_PREFIX
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    log_dir: Path | None = None
    min_period: float = 1.0  # s between estimate updates
    setup: dict | None = None  # a Setup from the config file, used if none arrives on the wire
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    queue_size: int = 1_000_000
    flush_period: float = 0.1  # s: the log is flushed to disk at least this often while messages arrive


class EyesyncService:
    """One robot's estimator on a Zenoh session. ``start()``, then ``stop()`` (or use ``with``)."""

    def __init__(self, cfg: ServiceConfig):
        check_id("robot id", cfg.robot)
        for part in cfg.prefix.split("/"):
            check_id("key prefix segment", part)
        self.cfg = cfg
        self.estimator = Estimator(cfg.estimator)
        self._queue: queue.Queue = queue.Queue(cfg.queue_size)
        self._stop = threading.Event()
        self._latest: dict | None = None
        self._latest_json: bytes | None = None
        self._last_error: str | None = None
        self._lock = threading.Lock()  # guards _latest* and the counters read by the status queryable
        self._received = {t: 0 for t in INPUT_TOPICS}
        self._accepted = {t: 0 for t in INPUT_TOPICS}
        self._dropped = 0
        self._update_s: list[float] = []
        self._arrival_to_estimate_s: list[float] = []
        self._replayed = 0
        self._writer: LogWriter | None = None
        self._unflushed = 0
        self._session = None
        self._entities: list = []
        self._worker: threading.Thread | None = None
        self.log_path: Path | None = None

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> "EyesyncService":
        self._replay_logs()
        if self.cfg.setup is not None and self.estimator.setup is None:
            self._ingest("setup", json.dumps(self.cfg.setup).encode(), time.time_ns())
        self._session = zenoh.open(self.cfg.zenoh.config())
        s, p, r = self._session, self.cfg.prefix, self.cfg.robot
        for topic in INPUT_TOPICS:
            self._entities.append(s.declare_subscriber(key(p, r, topic), self._on_sample_for(topic)))
        self._publisher = s.declare_publisher(key(p, r, "estimate"))
        self._entities.append(self._publisher)
        self._entities.append(s.declare_queryable(key(p, r, "estimate"), self._on_estimate_query))
        self._entities.append(s.declare_queryable(key(p, r, "status"), self._on_status_query))
        self._entities.append(s.liveliness().declare_token(key(p, r, "alive")))
        self._worker = threading.Thread(target=self._run, name=f"eyesync-{r}", daemon=True)
        self._worker.start()
        log.info("eyesync serving robot %r under %s/%s (log %s)", r, p, r, self.log_path)
        return self

    def stop(self) -> None:
        """Stop ingest, finish the queue, flush and close the log, close the session."""
        if self._stop.is_set():
            return
        self._stop.set()
        for e in self._entities:
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
        if self._worker is not None:
            self._worker.join()
        if self._writer is not None:
            self._writer.close()
        if self._session is not None:
            self._session.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- ingest ------------------------------------------------------------------------------------

    def _on_sample_for(self, topic: str):
        def on_sample(sample):
            try:
                self._queue.put_nowait((topic, sample.payload.to_bytes(), time.time_ns()))
            except queue.Full:
                with self._lock:
                    self._dropped += 1
        return on_sample

    def _ingest(self, topic: str, payload: bytes, t_ns: int, log_it: bool = True) -> bool:
        self._received[topic] += 1
        if not self.estimator.add(topic, payload):
            return False
        self._accepted[topic] += 1
        if log_it:
            self._log(topic, payload, t_ns)
        return True

    def _log(self, topic: str, payload: bytes, t_ns: int) -> None:
        if self.cfg.log_dir is None:
            return
        if self._writer is None:
            self.cfg.log_dir.mkdir(parents=True, exist_ok=True)
            n = len(list(self.cfg.log_dir.glob(f"{self.cfg.robot}-*.mcap")))
            self.log_path = self.cfg.log_dir / f"{self.cfg.robot}-{n:04d}.mcap"
            self._writer = LogWriter(self.log_path)
            # Each file stands alone: it starts with the Setup in force.
            if self.estimator.setup is not None and topic != "setup":
                self._writer.write("setup", self.estimator.setup.raw, t_ns)
        self._writer.write(topic, payload, t_ns)
        self._unflushed += 1

    def _replay_logs(self) -> None:
        if self.cfg.log_dir is None or not self.cfg.log_dir.is_dir():
            return
        for path in sorted(self.cfg.log_dir.glob(f"{self.cfg.robot}-*.mcap")):
            for rec in read_log(path):
                if self._ingest(rec.topic, rec.data, rec.log_time_ns, log_it=False):
                    self._replayed += 1
        if self._replayed:
            log.info("replayed %d messages from %s", self._replayed, self.cfg.log_dir)

    # -- estimation --------------------------------------------------------------------------------

    def _run(self) -> None:
        pending_camera: list[int] = []  # arrival times of camera messages not yet in an estimate
        last_update = last_flush = 0.0
        if self._replayed:
            self._update(pending_camera)
        while True:
            try:
                topic, payload, t_ns = self._queue.get(timeout=0.05)
            except queue.Empty:
                topic = None
            if topic is not None:
                if self._ingest(topic, payload, t_ns) and topic.startswith("camera/"):
                    pending_camera.append(t_ns)
                if not self._queue.empty() and time.monotonic() - last_flush < self.cfg.flush_period:
                    continue  # drain what arrived before solving
            if self._unflushed and time.monotonic() - last_flush >= self.cfg.flush_period:
                # A kill -9 loses at most the accepted messages of the last flush period.
                self._writer.flush()
                self._unflushed = 0
                last_flush = time.monotonic()
            if self._stop.is_set() and self._queue.empty():
                break
            if pending_camera and time.monotonic() - last_update >= self.cfg.min_period:
                self._update(pending_camera)
                last_update = time.monotonic()
        if pending_camera:
            self._update(pending_camera)
        if self._writer is not None:
            self._writer.flush()

    def _update(self, pending: list[int]) -> None:
        t0 = time.perf_counter()
        try:
            estimate = self.estimator.solve()
        except EyesyncError as err:
            with self._lock:
                self._last_error = str(err)
            pending.clear()
            return
        payload = json.dumps(estimate).encode()
        now = time.time_ns()
        with self._lock:
            self._latest, self._latest_json, self._last_error = estimate, payload, None
            self._update_s.append(time.perf_counter() - t0)
            self._arrival_to_estimate_s.extend((now - t) * 1e-9 for t in pending)
        pending.clear()
        if not self._stop.is_set():
            self._publisher.put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)

    # -- answers -----------------------------------------------------------------------------------

    @property
    def latest(self) -> dict | None:
        with self._lock:
            return self._latest

    def status(self) -> dict:
        with self._lock:
            latest = self._latest
            upd, lat = np.array(self._update_s), np.array(self._arrival_to_estimate_s)
            return {
                "robot": self.cfg.robot,
                "received": dict(self._received),
                "accepted": dict(self._accepted),
                "rejected": self.estimator.rejections.as_dict(),
                "dropped_queue_full": self._dropped,
                "queue_depth": self._queue.qsize(),
                "replayed_from_logs": self._replayed,
                "updates": len(upd),
                "update_s": _percentiles(upd),
                "arrival_to_estimate_s": _percentiles(lat),
                "last_error": self._last_error,
                "not_yet_determined": (latest or {}).get("stats", {}).get("undetermined", {}),
                "log": str(self.log_path) if self.log_path else None,
            }

    def _on_estimate_query(self, query) -> None:
        with self._lock:
            payload, err = self._latest_json, self._last_error
        if payload is None:
            query.reply_err(json.dumps({"error": err or "no estimate yet: waiting for a Setup and camera data"}).encode())
        else:
            query.reply(query.key_expr, payload, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_status_query(self, query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)


def _percentiles(x: np.ndarray) -> dict | None:
    if len(x) == 0:
        return None
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()),
            "n": int(len(x))}
