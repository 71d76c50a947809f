"""``eyesync serve``: the long-running service beside one robot.

Four parts, so that neither a solve nor the disk ever holds up ingest (docs/service.md):

- **Zenoh** hands joint states to a FIFO channel the worker empties (no Python per sample on its
  threads); camera and Setup messages to a callback that only enqueues the raw payload.
- **The worker thread** validates each message at the boundary (``service.messages.parse``, duplicates
  by ``seq``), counts rejections by reason, keeps a bounded window of joint states, and folds each line
  frame into the live estimate once the joint states after its exposure have arrived (bounded wait):
  one linearization per frame at the last batch solution (``service.incremental``). Each frame's state,
  and the published estimate that first includes each camera message, is ``service.frame_ledger``'s.
  It publishes the Estimate after each update (rate-limited) and answers ``get`` on ``estimate`` and
  ``status``.
- **The log process** (``service.log_process``) appends every accepted message to the MCAP log
  (rotating files).
- **The batch solve** runs in a child process (``service.relinearizer``) over every accepted message:
  it is the periodic relinearization, and its answer (with the frames since its snapshot folded in)
  replaces the live one. Board views enter the estimate this way (a handful of standing-still views;
  each needs its own flange pose).

On start, the logs already in ``log_dir`` are replayed, so a restarted service resumes where it stopped.
On SIGINT/SIGTERM (``stop()``): ingest stops, the queue is drained, a final batch solve of everything
gives the last Estimate (equal to ``eyesync solve`` of the logs), the log is closed, then the session.
"""

from __future__ import annotations

import dataclasses
import gc
import importlib
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
import zenoh

from eyesync.factors.errors import EyesyncError
from eyesync.factors.kernels import load_cached
from eyesync.service.estimator import MAX_EARLY_JOINT_STATES, EstimatorConfig
from eyesync.service.foxglove import EstimateLogger
from eyesync.service.frame_ledger import BatchRef, FrameLedger
from eyesync.service.identity import ALIVE, SecondServiceWatch, ServiceIdentity, refuse_second, setup_sha256
from eyesync.service.incremental import REFOLD_CHUNK, IncrementalLine, joint_step, joints_after
from eyesync.service.joint_buffer import JointWindow, SeqWindow
from eyesync.service.log import LogError, read_log
from eyesync.service.log_process import SET_ASIDE_SUFFIX, LogProcess, log_files
from eyesync.service.messages import (JointState, LineDetection, MessageError, RejectionCounter, Setup, accept_setup,
                              check_seq, joint_state_in_robot_order, parse)
from eyesync.service.planning import next_views_advice
from eyesync.service.plausibility import RobotClock, accept_joint_batch, check_setup
from eyesync.service.relinearizer import Relinearizer, Solved, freeze_heap, trim_heap
from eyesync.service.scheduling import ZenohThreads, worker_scheduling, zenoh_priority
from eyesync.service.zenoh_io import DEFAULT_PREFIX, INPUT_TOPICS, ZenohOptions, check_id, key, open_session

log = logging.getLogger(__name__)

# Under load (the last ingest pass left messages waiting) ready line frames are folded together: held
# until _COALESCE_FRAMES are ready or the first has been ready for _COALESCE_S.
_COALESCE_FRAMES = 2
_COALESCE_S = 0.004
_MAX_FOLD_FRAMES = 16  # the most frames a fold takes at once when catching up (one kernel call: ~2-3 ms)
# A batch answer's refold of the frames the solver process had not seen: REFOLD_CHUNK frames per fold,
# for at most _ADOPT_BUDGET_S per worker pass (a frame that arrives meanwhile waits for it).
_ADOPT_BUDGET_S = 0.003
# What the live path imports where it is used (so a board log's `eyesync solve` goes without): imported at the
# start, not inside the first publish (scipy.spatial.transform for the Foxglove frame: a 0.1-0.18 s publish)
# or the first frame that starts a reference (the KD-tree).
_LIVE_MODULES = ("scipy.spatial", "scipy.spatial.transform")
_IDLE_S = 0.005  # s the worker sleeps at most on its queue (a camera message wakes it at once)
_POLL_MIN_S = 0.0005  # s it sleeps at least while a frame waits for its joint states
_JOINT_BATCH = 64  # joint states taken from Zenoh's channel and checked together
_FORWARD_PERIOD = 0.01  # s between hand-overs of accepted messages to the log and batch processes
# s between giving freed heap back to the OS (glibc keeps it: the service's RSS swung 290-360 MB with
# ~60 MB of it free; a trim takes 0.2-6 ms)
_TRIM_PERIOD = 10.0


@dataclass
class ServiceConfig:
    robot: str
    prefix: str = DEFAULT_PREFIX
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    log_dir: Path | None = None
    min_period: float = 0.0  # s between published estimates (0: after every update)
    relinearize_period: float = 1.0  # s between the starts of two batch solves (when new data came)
    # At most this fraction of the time solving: a solve that took S s is followed by the next no sooner
    # than S / relinearize_duty after its start. The batch child then leaves the service's own process a
    # core on a 2-core machine (at 5x real time it solved back to back: 0.6 s solves every 0.8 s).
    relinearize_duty: float = 0.33
    # The duty cycle gives way when the live estimate needs a new linearization: when the fold has moved it
    # more than ``diverge_sigma`` of its own sigmas from its linearization point (any of X, dt, dz, da), the next
    # batch solve starts as soon as the solver is free; and it never holds one back longer than
    # ``max_batch_interval`` s (one slow solve held the next back ~20 s while the live estimate drifted
    # up to 41 mm, 329 sigma in dz, from the batch answer; issue 15).
    diverge_sigma: float = 3.0
    max_batch_interval: float = 5.0
    # Also another Gauss-Newton pass of the live frames at the live estimate when it diverges
    # (``IncrementalLine.relinearization_due``): offline on the example, 16 of 79 checks over 3 sigma of the
    # batch of the same data without, 3 with (benchmarks/live_fold_accuracy.py).
    relinearize_live: bool = True
    # The batch child's niceness: on a busy machine its solves (a core for ~0.5 s each) starved the worker
    # (5x real time: clusters of frames 30-80 ms late). Mild, so that it still keeps up: at +10 it fell
    # behind in an hour-long run as fast as the service could take it (session 3).
    batch_nice: int = 5
    # SCHED_FIFO priority of the worker thread (1-99; 0: the normal scheduler). With the normal one the worker
    # waited in the run queue behind the other processes on a 2-core machine: per-frame update p99 1.1-1.4 ms
    # wall for 0.6-0.7 ms of CPU; at priority 10, 0.5-0.7 ms, equal to its CPU (docs/service.md, "Scheduling").
    # Low, so the robot's own real-time threads (controllers run at 50-90) still come first. Zenoh's I/O threads
    # one step below (``service.scheduling``). Not permitted (an unprivileged user without an rtprio limit): the
    # normal scheduler, and status says why.
    worker_priority: int = 10
    setup: dict | None = None  # a Setup from the config file, used if none arrives on the wire
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    queue_size: int = 1_000_000
    # Joint states wait in Zenoh's own channel (no Python per sample); bounded by count, as Zenoh's channels
    # are: ~370 B a small joint state (measured), so 100k hold ~37 MB, ~100 s at 1 kHz. With 1M the hour-long
    # soak's service grew +1.3 GB while its worker was far behind (~1M samples, hostile 8.5 MB ones among them).
    # Full, Zenoh stops reading that link: the publisher's congestion control drops (counted there; here
    # they show as joint_state_gaps) instead of this process growing.
    joint_channel_size: int = 100_000
    # Bytes, not only messages: 150 slow-to-parse 7.4 MB messages took +1.4 GB queued. Over either bound a
    # message is rejected as "overloaded" (counted). queue_bytes: camera and Setup messages not yet taken;
    # handover_bytes: accepted messages the batch solver has not read yet (it reads between solves).
    queue_bytes: int = 64 * 2**20
    handover_bytes: int = 256 * 2**20
    log_pending_bytes: int = 256 * 2**20  # records the log process has not confirmed; beyond, counted lost
    # The batches of messages kept to rebuild a batch solver process that died; older ones are read back
    # from the log files (service/relinearizer.py).
    batch_replay_bytes: int = 64 * 2**20
    flush_period: float = 0.1  # s: the log is flushed to disk at least this often while messages arrive
    # s: at most one published Estimate (with its Foxglove channels, ~5 kB of JSON) logged per this, so the
    # log does not grow with the publishing rate; the last one is always logged (service/foxglove.py); None: none
    log_estimate_period: float | None = 0.5
    joint_window: int = 120_000  # joint states kept for placing frames (2 min at 1 kHz)
    max_frame_wait: float = 1.0  # s a line frame waits for the joint states after its exposure
    rotate_bytes: int = 256 * 2**20  # a new log file after this many payload bytes
    # or after this long: the MCAP writer keeps one chunk index per flush (10 a second) until the file
    # closes, ~0.7 kB each, so an hour-long file held ~25 MB of them
    rotate_seconds: float = 600.0
    final_solve_timeout: float = 600.0  # s that stop() waits for the last batch solve
    # Line frames the batch solver keeps (5 min at 50 Hz); older ones are summarized into one factor on the
    # calibration (service/line_summary.py), so its memory and solve time stay bounded. Runs with fewer
    # line frames give exactly the batch command's answer; longer ones are within ~1 sigma of it.
    batch_line_frames: int | None = 15_000
    profile: Path | None = None  # a cProfile of the worker thread is written here on exit (diagnostics)
    # Start even when another service of this robot is live (its liveliness token seen within
    # second_service_wait s): both then publish on one key (docs/deployment.md).
    allow_second: bool = False
    second_service_wait: float = 1.0


@dataclass
class _Taking:
    """A batch answer being adopted (the frame ledger's ``Adoption.payload``) and its live estimate."""
    got: Solved
    live: IncrementalLine | None
    work_s: float = 0.0  # worker time spent on it so far


def _batch_ref(got: Solved) -> BatchRef:
    """What the frame ledger needs of a batch answer (it skips line frames stamped past its joint states)."""
    return BatchRef(got.n_messages, got.anchor.stamp_limit if got.anchor is not None else np.inf)


class EyesyncService:
    """One robot's estimator on a Zenoh session. ``start()``, then ``stop()`` (or use ``with``)."""

    def __init__(self, cfg: ServiceConfig):
        check_id("robot id", cfg.robot)
        for part in cfg.prefix.split("/"):
            check_id("key prefix segment", part)
        if not 0.0 < cfg.relinearize_duty <= 1.0:
            raise EyesyncError(f"relinearize_duty must be in (0, 1], got {cfg.relinearize_duty!r}")
        self.cfg = cfg
        self.rejections = RejectionCounter()
        self.setup: Setup | None = None
        self._seqs = {t: SeqWindow() for t in INPUT_TOPICS if t != "setup"}
        self._joints = JointWindow(cfg.joint_window)
        self._early_joints: list[tuple] = []  # (JointState, payload, arrival ns) before the Setup: judged at it
        self._clock = RobotClock()  # the last joint state's stamp: plausible stamps lie near it
        # (window size when measured, s): the joint sampling step; 1 ms, a conservative guess, until measured
        self._joint_step = (0, 1e-3)
        self._joint_rate, self._joint_clock = 1.0, (-np.inf, None)  # robot s per wall s; (monotonic s, stamp)
        # SimpleQueue (C): queue.Queue's locks and conditions cost ~10 us a message at 5 kHz. Bounded by hand.
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # Setup and camera messages
        self._queued_bytes = 0  # their payload bytes (guarded by _queue_lock: Zenoh's threads and the worker)
        self._queue_lock = threading.Lock()
        self._joint_samples = None  # the joint states' zenoh.Handler (FifoChannel), set by start()
        self._behind = False  # the last ingest pass left messages waiting (out of time, or to fold a frame first)
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards _latest* and the counters read by the status queryable
        self._latest: dict | None = None
        self._latest_json: bytes | None = None
        self._last_error: str | None = None
        self._received = {t: 0 for t in INPUT_TOPICS}
        self._accepted = {t: 0 for t in INPUT_TOPICS}
        self._dropped = 0
        self._replayed = 0
        self._logs_set_aside = 0  # old logs unreadable at start (renamed *.corrupt)
        self._frame_update_s = _Recent(20_000)
        self._kernels_loaded = threading.Event()  # this process's compiled kernels (status.kernels_loaded)
        self._scheduling = "not started"  # what the worker thread runs under (``worker_scheduling``)
        # Zenoh's runtime threads one step below the worker (swept again each second: new links start their own)
        self._zenoh_threads = ZenohThreads(zenoh_priority(self.cfg.worker_priority))
        # The same folds' CPU time in this thread: what the wall time has beyond it is the machine's (the
        # worker descheduled, or waiting for the GIL), not the fold's cost.
        self._frame_update_cpu_s = _Recent(20_000)
        self._worker_time = WorkerTime()  # where the worker's passes spend their time (status "worker")
        self._publish_s = _Recent(20_000)
        self._arrival_to_estimate_s = _Recent(20_000)
        self._batch_s = _Recent(1000)
        self._adopt_s = _Recent(1000)  # taking a batch answer (refold)
        self._internal_errors: dict[str, int] = {}
        # The live estimate watched (ServiceConfig.diverge_sigma): its distance from its anchor in the anchor's
        # sigmas, now and the largest seen; batch solves started before the duty cycle allowed, by cause; batch
        # answers taken after a divergence was published (whether the duty cycle had to give way or not).
        self._divergence = {"sigma": 0.0, "max_sigma": 0.0, "early_relinearizations": 0, "late_relinearizations": 0,
                            "live_relinearizations": 0, "relinearized_after_divergence": 0}
        self._diverged_seen = False  # a published live estimate past diverge_sigma since the last batch answer
        self._batch_error: str | None = None
        # Live state
        self._batch: Solved | None = None  # the last batch solve's answer
        self._live: IncrementalLine | None = None
        # Each line frame's state (waiting for joints, ready, live, held for a batch) and which estimate
        # each camera message first enters (service/frame_ledger.py)
        self._ledger = FrameLedger()
        # frames the live fold had left for a batch solve when one was last asked for: new ones ask for one
        # early (the duty cycle gives way), e.g. past the board-only anchor's frame limit (service/incremental.py)
        self._held_at_request = 0
        self._starved = False  # line frames came with no live estimate to fold them into
        self._held_early_requests = 0
        self._last_request = -np.inf  # monotonic s of the last batch solve asked for
        self._outbox: list[tuple[str, bytes]] = []  # accepted messages not yet sent to the batch solver
        self._dirty = False  # a published estimate is due
        self._batch_new_data = False  # camera data since the last batch request
        self._relin: Relinearizer | None = None
        self._batch_restarts_seen = 0
        # Log (written by a process of its own: service/log_process.py)
        self._logp: LogProcess | None = None
        self._log_out: list[tuple[str, bytes, int]] = []  # accepted messages not yet sent to it
        self._last_log_ns = 0  # log_time of the last message logged
        self._estimate_log = EstimateLogger(self.cfg.log_estimate_period)  # which Estimates are logged
        self._session = None
        self._publisher = None
        self._entities: list = []
        self._worker: threading.Thread | None = None
        self.identity = ServiceIdentity(cfg.robot, cfg.prefix)  # in every Estimate and the status
        self._second: SecondServiceWatch | None = None

    # -- life cycle ------------------------------------------------------------------------------

    def start(self) -> "EyesyncService":
        self.cfg.zenoh.config()  # a bad Zenoh file or endpoint fails here, before any child process starts
        try:
            return self._start()
        except BaseException:
            self.stop()  # what did start (log process, batch solver) is closed, not left running
            raise

    def _start(self) -> "EyesyncService":
        # The compiled kernels' cached code loads beside the start (~1 s of CPU once a process): inside the
        # first live update it made that update 1.1 s. What the imports made is frozen first (it can take the
        # kernel thread seconds to get its share of the GIL once messages flow).
        for name in _LIVE_MODULES:
            importlib.import_module(name)
        freeze_heap()
        threading.Thread(target=_load_kernels_and_freeze, args=(self._kernels_loaded,), name="eyesync-kernels",
                         daemon=True).start()
        # The session first: a second service of this robot is refused before it touches the log folder.
        self._session = open_session(self.cfg.zenoh)
        if not self.cfg.allow_second:
            refuse_second(self._session, self.cfg.prefix, self.cfg.robot, self.cfg.second_service_wait)
        if self.cfg.log_dir is not None:  # first: it waits for a killed predecessor's log to be finished
            self._logp = LogProcess(self.cfg.log_dir, self.cfg.robot, self.cfg.rotate_bytes, self.cfg.rotate_seconds,
                                    self.cfg.flush_period, max_pending_bytes=self.cfg.log_pending_bytes)
        log_dir, robot = self.cfg.log_dir, self.cfg.robot
        self._relin = Relinearizer(dataclasses.replace(self.cfg.estimator, max_line_frames=self.cfg.batch_line_frames),
                                   nice=self.cfg.batch_nice, replay_bytes=self.cfg.batch_replay_bytes,
                                   log_paths=(lambda: log_files(log_dir, robot)) if log_dir is not None else None)
        self._replay_logs()
        if self.cfg.setup is not None and self.setup is None:
            self._ingest("setup", json.dumps(self.cfg.setup).encode(), time.time_ns())
        s, p, r = self._session, self.cfg.prefix, self.cfg.robot
        for topic in INPUT_TOPICS:
            if topic == "joint_states":
                # Joint states (1-5 kHz) wait in a Zenoh FIFO channel that the worker empties: a Python
                # callback per sample took the GIL from the worker thousands of times a second (at 5x real
                # time the frames queued behind them: latency p99 0.44 s). Full, it blocks Zenoh's reader,
                # so the publisher's congestion control decides (nothing is dropped here).
                sub = s.declare_subscriber(key(p, r, topic), zenoh.handlers.FifoChannel(self.cfg.joint_channel_size))
                self._joint_samples = sub.handler
            else:
                sub = s.declare_subscriber(key(p, r, topic), self._on_sample_for(topic))
            self._entities.append(sub)
        self._publisher = s.declare_publisher(key(p, r, "estimate"))
        self._entities.append(self._publisher)
        self._entities.append(s.declare_queryable(key(p, r, "estimate"), self._on_estimate_query))
        self._entities.append(s.declare_queryable(key(p, r, "status"), self._on_status_query))
        self._entities.append(s.liveliness().declare_token(key(p, r, ALIVE)))
        self._entities.append(s.liveliness().declare_token(self.identity.run_token))
        self._second = SecondServiceWatch(s, self.identity)
        self._entities.append(self._second.subscriber)
        self._worker = threading.Thread(target=self._run, name=f"eyesync-{r}", daemon=True)
        self._worker.start()
        log.info("eyesync serving robot %r under %s/%s, run %s (log %s)", r, p, r, self.identity.run_id, self.log_path)
        return self

    def stop(self) -> None:
        """Stop ingest, finish the queue and a last batch solve, close the log and the session."""
        if self._stop.is_set():
            return
        self._stop.set()
        for e in self._entities:
            if e is self._publisher:
                continue
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
        if self._worker is not None:
            self._worker.join()
        if self._logp is not None:
            self._logp.close()
        if self._relin is not None:
            self._relin.close()
        try:
            self._publisher.undeclare()
        except (zenoh.ZError, AttributeError):
            pass
        self._entities.clear()
        if self._session is not None:
            self._session.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- ingest ------------------------------------------------------------------------------------

    def _on_sample_for(self, topic: str):
        def on_sample(sample):
            payload = sample.payload.to_bytes()
            with self._queue_lock:
                full = (self._queue.qsize() >= self.cfg.queue_size
                        or self._queued_bytes + len(payload) > self.cfg.queue_bytes)
                if not full:
                    self._queued_bytes += len(payload)
            if full:
                with self._lock:
                    self._dropped += 1
                self.rejections.add(topic, MessageError(
                    "overloaded", f"{topic}: queue full ({self.cfg.queue_size} messages or "
                                  f"{self.cfg.queue_bytes / 2**20:g} MiB waiting): message dropped"))
                return
            self._queue.put((topic, payload, time.time_ns()))
        return on_sample

    def _next_queued(self, timeout: float | None = None):
        """The next camera or Setup message (``queue.Empty`` when none): ``(topic, payload, arrival ns)``."""
        item = self._queue.get(timeout=timeout) if timeout is not None else self._queue.get_nowait()
        with self._queue_lock:
            self._queued_bytes -= len(item[1])
        return item

    def _validate(self, topic: str, payload: bytes):
        msg = parse(topic, payload)
        if isinstance(msg, Setup):
            if accept_setup(self.setup, msg):  # the rules the batch solver's Estimator applies (messages.py)
                check_setup(msg)  # service/plausibility.py
                self.setup = msg
        elif isinstance(msg, JointState) and self.setup is None:
            self._clock.check(msg, None)
            if len(self._early_joints) >= MAX_EARLY_JOINT_STATES:
                raise MessageError("before_setup", f"joint_states: more than {MAX_EARLY_JOINT_STATES} before "
                                                   f"the Setup; the robot's joints are not known yet")
            self._clock.accepted(msg)
        else:
            if isinstance(msg, JointState):
                msg = joint_state_in_robot_order(msg, self.setup.robot)
            self._clock.check(msg, self.setup)
            check_seq(topic, msg, self._seqs[topic])
            self._clock.accepted(msg)
        return msg

    def _judge_early_joints(self, log_it: bool) -> None:
        """Joint states taken before the Setup (their channel and the Setup's are not ordered), held unjudged,
        judged now as after the Setup: the good ones logged (after the Setup), with the batch solver and in
        the live window, the others refused by reason. The first pre-Setup state's length had set the one
        every later state must have: one hostile 1-angle state first got every good one refused."""
        early, self._early_joints = self._early_joints, []
        for js, payload, t_ns in early:
            try:
                js = joint_state_in_robot_order(js, self.setup.robot)
                self._clock.check(js, self.setup)
                check_seq("joint_states", js, self._seqs["joint_states"])
                self._clock.accepted(js)
            except MessageError as err:
                self.rejections.add("joint_states", err)
                continue
            self._accepted["joint_states"] += 1
            if log_it and self._logp is not None:
                self._last_log_ns = max(t_ns, self._last_log_ns)
                self._log_out.append(("joint_states", payload, self._last_log_ns))
            self._outbox.append(("joint_states", payload))
            self._joints.add(js.stamp, js.position)

    def _ingest(self, topic: str, payload: bytes, t_ns: int, log_it: bool = True) -> bool:
        """Validate, log, and hand one message to the live state and the batch solver."""
        self._received[topic] += 1
        try:
            if log_it and self._relin.pending_bytes > self.cfg.handover_bytes:
                # Every accepted message goes to the batch solver: when it cannot take more, accept no more.
                raise MessageError("overloaded", f"{topic}: the batch solver is {self.cfg.handover_bytes / 2**20:g} "
                                                 f"MiB behind: message refused")
            msg = self._validate(topic, payload)
        except MessageError as err:
            self.rejections.add(topic, err)
            return False
        if isinstance(msg, JointState) and self.setup is None:
            self._early_joints.append((msg, payload, t_ns))  # judged when the Setup comes
            return True
        self._accepted[topic] += 1
        if log_it and self._logp is not None:
            # Camera messages are stamped when Zenoh hands them over, joint states when the worker takes
            # them from their channel, so arrival times can step back a little; the log keeps them in the
            # order the service took them (readers sort by log_time: a file must not start before its Setup).
            self._last_log_ns = max(t_ns, self._last_log_ns)
            self._log_out.append((topic, payload, self._last_log_ns))
        index = self._relin.forwarded + len(self._outbox)
        self._outbox.append((topic, payload))
        if isinstance(msg, JointState):
            self._joints.add(msg.stamp, msg.position)
        elif isinstance(msg, Setup) and self._early_joints:
            self._judge_early_joints(log_it)
        elif topic.startswith("camera/"):
            self._batch_new_data = True
            if isinstance(msg, LineDetection):
                self._ledger.line_frame(msg, msg.stamp, index, t_ns)
            else:
                self._ledger.other_camera(index, t_ns)
        return True

    def _replay_logs(self) -> None:
        if self.cfg.log_dir is None or not self.cfg.log_dir.is_dir():
            return
        setup_payload = None  # the Setup in force, as logged
        for path in log_files(self.cfg.log_dir, self.cfg.robot):
            try:
                records = read_log(path)  # a corrupt chunk is logged and skipped; the rest is used
            except LogError as err:
                self._set_aside(path, str(err))
                continue
            for rec in records:
                if rec.topic == "setup" and self.setup is not None and _same_json(rec.data, self.setup.raw):
                    continue  # each file repeats the Setup
                if self._ingest(rec.topic, rec.data, rec.log_time_ns, log_it=False):
                    self._replayed += 1
                    if rec.topic == "setup":
                        setup_payload = rec.data
            self._forward()
        if setup_payload is not None and self._logp is not None:
            # The new file must stand alone (eyesync solve of it needs the Setup): it starts with the replayed one.
            self._last_log_ns = max(time.time_ns(), self._last_log_ns)
            self._log_out.append(("setup", setup_payload, self._last_log_ns))
        self._ledger.replayed()  # replayed messages enter through the first batch solve
        self._batch_new_data = self._replayed > 0
        if self._replayed:
            log.info("replayed %d messages from %s", self._replayed, self.cfg.log_dir)

    def _set_aside(self, path: Path, why: str) -> None:
        """An old log that cannot be read is renamed ``*.corrupt`` (kept for a look), so it no longer blocks a start."""
        target = path.with_name(path.name + SET_ASIDE_SUFFIX)
        try:
            path.rename(target)
            log.warning("%s; set aside as %s", why, target.name)
        except OSError as err:
            log.warning("%s; skipped (cannot set it aside: %s)", why, err.strerror or err)
        self._logs_set_aside += 1

    def _forward(self) -> None:
        self._relin.feed(self._outbox)
        self._outbox = []
        if self._logp is not None:
            self._logp.write(self._log_out)
            self._log_out = []

    def _supervise(self) -> None:
        """The children: a dead one is restarted (inside ``poll``) and reported; records not logged are counted.

        Messages the log process could not write (disk full, folder gone) are still used.
        """
        if self._relin.restarts != self._batch_restarts_seen:
            self._batch_restarts_seen = self._relin.restarts
            with self._lock:
                self._last_error = f"the batch solver process died; restarted (pid {self._relin.pid})"
        if self._relin.lost is not None:
            with self._lock:
                self._last_error = self._relin.lost
        if self._logp is None:
            return
        first, restarts = self._logp.errors == 0, self._logp.restarts
        if self._logp.poll() or self._logp.restarts != restarts:
            if first and self._logp.errors:
                log.error("cannot write the log (%s); retrying with a new file, further errors only counted",
                          self._logp.last_error)
            with self._lock:
                self._last_error = self._logp.last_error

    @property
    def lost(self) -> list[str]:
        """Why a child process was lost and not recovered (empty when none was): the final Estimate misses
        data (batch solver), or the log stopped (log process). ``eyesync serve`` then exits with status 4."""
        why = [self._relin.lost] if self._relin is not None and self._relin.lost else []
        if self._logp is not None and self._logp.gave_up:
            why.append(self._logp.last_error or "the log process could not be restarted")
        return why

    @property
    def log_path(self) -> Path | None:
        """The log file written last."""
        return self._logp.path if self._logp is not None else None

    # -- estimation --------------------------------------------------------------------------------

    def _run(self) -> None:
        self._scheduling = worker_scheduling(self.cfg.worker_priority)
        self._zenoh_threads.sweep()
        if self.cfg.profile is None:
            return self._loop()
        import cProfile

        prof = cProfile.Profile()
        try:
            prof.runcall(self._loop)
        finally:
            prof.dump_stats(str(self.cfg.profile))

    def _loop(self) -> None:
        last_publish = last_poll = last_adopt = last_forward = last_trim = last_sweep = 0.0
        clock, work = time.perf_counter, self._worker_time
        while True:
            stopping = self._stop.is_set()
            try:
                t0 = clock()
                idle = self._take_messages()
                t1 = clock()
                self._fold_ready_frames()
                t2 = clock()
                now = time.monotonic()
                # The children get what was accepted every 10 ms: each hand-over wakes a sender thread,
                # which takes the GIL from the worker.
                if now - last_forward >= _FORWARD_PERIOD:
                    self._forward()
                    last_forward = now
                t3 = clock()
                if self._dirty and now - last_publish >= self.cfg.min_period:
                    self._publish()
                    last_publish = now
                t4 = clock()
                if not self._behind or now - last_adopt >= 0.02:  # spare time, or every 20 ms under load
                    self._continue_adoption(_ADOPT_BUDGET_S)
                    last_adopt = now
                t5 = clock()
                # Each poll is a syscall that gives up the GIL (measured: ~1 ms to get it back at 5 kHz of
                # callbacks); a batch answer comes every second or so, so 20 times a second is enough.
                if now - last_trim >= _TRIM_PERIOD:
                    trim_heap()
                    last_trim = now
                if now - last_sweep >= 1.0:  # Zenoh threads of links come up since (~30 us a sweep)
                    self._zenoh_threads.sweep()
                    last_sweep = now
                if now - last_poll >= 0.05:
                    got, last_poll = self._relin.poll(), now
                    if got is not None:
                        self._take_batch(got)
                    self._supervise()
                t6 = clock()
                self._relinearize_live_if_diverged()
                self._request_batch_if_due(now)
                work.add(idle, t1 - t0 - idle, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, clock() - t6)
            except Exception as err:  # noqa: BLE001 - the worker must outlive any bug; it is reported
                self._internal_error(err)
            if stopping and self._queue.empty() and self._take_joint_states(time.monotonic() + 1.0)[0] == 0:
                break
        self._finish()

    def _request_batch_if_due(self, now: float) -> None:
        """Ask for a batch solve when new camera data came and the duty cycle allows (``ServiceConfig``).

        It gives way when the live estimate diverged, or when the live fold left line frames for a batch solve
        since the last request (past the board-only anchor's frame limit, or off the reference curve: only a
        batch solve brings them; the first solve with line data came up to ~330 ms late at 5x real time).
        With no live estimate to fold line frames into at all it asks as soon as the solver is free: at 5x
        real time the first answer, of the first board view or two, gave none, and the duty cycle held the
        next back until the robot had followed the line for 1-3 s (its first ~125 frames that late).
        """
        if not self._batch_new_data or self._relin.busy or self.setup is None:
            return
        starved = self._starved and self._live is None
        duty = self._batch_s.last / self.cfg.relinearize_duty if len(self._batch_s) else 0.0
        period = max(self.cfg.relinearize_period, duty)
        diverged = self._divergence["sigma"] > self.cfg.diverge_sigma
        held = self._ledger.counts["waiting_for_batch"] != self._held_at_request
        if diverged or held:
            period = self.cfg.relinearize_period
        period = 0.0 if starved else min(period, max(self.cfg.max_batch_interval, self.cfg.relinearize_period))
        if now - self._last_request < period:
            return
        if not starved and now - self._last_request < max(self.cfg.relinearize_period, duty):  # duty gave way
            if diverged or not held:
                self._divergence["early_relinearizations" if diverged else "late_relinearizations"] += 1
            else:
                self._held_early_requests += 1
        self._forward()  # everything accepted so far is in the solve
        self._relin.request()
        self._batch_new_data, self._last_request, self._starved = False, now, False
        self._held_at_request = self._ledger.counts["waiting_for_batch"]

    def _take_messages(self, budget_s: float = 0.002) -> float:
        """Ingest what has arrived, for up to ``budget_s``: camera messages first, then the joint states.

        In that order, a line frame finds the joint states that arrived with it. When nothing has arrived
        the worker sleeps on the camera queue for up to 1 ms (joint states do not wake it). Returns the
        seconds it slept there (with the wake-up: the GIL taken back).
        """
        deadline = time.monotonic() + budget_s
        n = 0
        try:
            while time.monotonic() < deadline:
                self._ingest(*self._next_queued())
                n += 1
        except queue.Empty:
            pass
        # Keeping up: stop at the joint state a waiting frame needs, to fold it first. Behind, frames are
        # folded together anyway, and stopping would only cut the ingest into more passes.
        taken, _ = self._take_joint_states(deadline, np.inf if self._behind else self._ready_at())
        n += taken
        # Behind: the budget ran out with messages left (the next passes fold frames together, adopt batch answers
        # later). Stopped at a waiting frame's joint state is not behind: that frame is folded now, the rest of
        # the channel taken next pass (counted behind, the frame had waited for a second one, ~4 ms).
        self._behind = time.monotonic() >= deadline
        if n == 0:
            t0 = time.perf_counter()
            try:
                item = self._next_queued(self._idle_timeout())
            except queue.Empty:
                return time.perf_counter() - t0
            slept = time.perf_counter() - t0
            self._ingest(*item)
            return slept
        return 0.0

    def _idle_timeout(self) -> float:
        """How long the worker may sleep on the camera queue, nothing having come (a camera message wakes it at
        once, a joint state does not): until the joint state the oldest waiting frame needs is due, at the
        joint stream's rate (robot s per wall s); ``_IDLE_S`` when no frame waits (joint states wait in
        Zenoh's channel meanwhile, taken in bulk). It had woken every 1 ms to take the few joint states come
        since: at 5x real time 20k takes of ~3 states (~100 us each, mostly fixed numpy cost) for 61k states."""
        if self._ledger.n_ready:  # frames to fold (held back to be folded together)
            return _POLL_MIN_S
        if not self._ledger.n_waiting:
            return _IDLE_S
        wait = (self._ready_at() - self._joints.last_stamp) / self._joint_rate
        return min(max(wait, _POLL_MIN_S), _IDLE_S)

    def _take_joint_states(self, deadline: float, until_stamp: float = np.inf) -> tuple[int, bool]:
        """Ingest the joint states waiting in Zenoh's channel; how many, and whether it stopped before the end.

        Until it is empty, ``deadline`` (monotonic s) or a joint state stamped ``until_stamp`` or later
        (the one a waiting line frame needs: it is folded first, the rest of the backlog after).
        """
        if self._joint_samples is None:
            return 0, False
        n, recv = 0, self._joint_samples.try_recv
        try:
            while True:
                batch = []
                while len(batch) < _JOINT_BATCH and (sample := recv()) is not None:
                    batch.append(sample.payload.to_bytes())
                if not batch:
                    return n, False
                self._ingest_joint_states(batch, time.time_ns())
                n += len(batch)
                now, (t_ref, s_ref) = time.monotonic(), self._joint_clock
                if now - t_ref >= 0.1:  # the stream's rate over the last ~0.1 s (replays run faster than 1x)
                    if s_ref is not None:
                        self._joint_rate = min(max((self._joints.last_stamp - s_ref) / (now - t_ref), 0.05), 100.0)
                    self._joint_clock = (now, self._joints.last_stamp)
                if self._joints.last_stamp >= until_stamp or now >= deadline:
                    return n, True
        except zenoh.ZError:  # "channel is empty and closed": the subscriber was undeclared (stop())
            self._joint_samples = None
        return n, False

    def _ingest_joint_states(self, payloads: list[bytes], t_ns: int) -> None:
        """``_ingest`` of joint states in arrival order, at once when all are plainly valid and new (the
        common case: ``plausibility.accept_joint_batch``), else one at a time (each with its own verdict)."""
        robot = self.setup.robot if self.setup is not None else None
        parsed = None
        if self._relin.pending_bytes <= self.cfg.handover_bytes and robot is not None:
            parsed = accept_joint_batch(payloads, self.setup, robot.n_joints, self._clock, self._seqs["joint_states"])
        if parsed is None:
            for p in payloads:
                try:
                    self._ingest("joint_states", p, t_ns)
                except Exception as err:  # noqa: BLE001 - a bug on one must not lose the others taken with it
                    self._internal_error(err)
            return
        stamps, _, positions = parsed
        B = len(payloads)
        self._received["joint_states"] += B
        self._accepted["joint_states"] += B
        if self._logp is not None:
            self._last_log_ns = max(t_ns, self._last_log_ns)
            self._log_out.extend(("joint_states", p, self._last_log_ns) for p in payloads)
        self._outbox.extend(("joint_states", p) for p in payloads)
        self._joints.add_batch(stamps, positions)

    def _internal_error(self, err: Exception) -> None:
        """A bug in a pass of the worker: reported, the live estimate restarts from the last batch solve.

        Nothing received is lost: every accepted message is logged and with the batch solver already.
        """
        kind = type(err).__name__
        if kind not in self._internal_errors:
            log.exception("internal error in the worker (each kind logged once)")
        self._internal_errors[kind] = self._internal_errors.get(kind, 0) + 1
        with self._lock:
            self._last_error = f"internal error, live estimate reset to the last batch solve: {err!r}"
        self._live = None
        self._ledger.reset_live(time.time_ns())
        self._dirty = self._batch is not None

    def _finish(self) -> None:
        """The last batch solve of everything: the final Estimate equals ``eyesync solve`` of the log."""
        self._forward()
        if self.setup is None:
            for _ in self._early_joints:  # counted, so received = accepted + rejected also here
                self.rejections.add("joint_states", MessageError(
                    "before_setup", "joint_states: no Setup came, so the robot's joints stayed unknown"))
            self._early_joints = []
            return
        t_end = time.monotonic() + self.cfg.final_solve_timeout
        if self._relin.busy:
            got = self._relin.wait(self.cfg.final_solve_timeout)
            if got is not None:
                self._take_batch(got, final=True)
        if self._batch is None or self._batch.n_messages < self._relin.forwarded:
            self._relin.request()
            got = self._relin.wait(max(t_end - time.monotonic(), 0.0))
            if got is None and self._relin.lost is not None:
                log.error("no final batch solve: %s", self._relin.lost)
            elif got is None:
                log.warning("the final batch solve did not finish in %.0f s", self.cfg.final_solve_timeout)
            else:
                self._take_batch(got, final=True)
        if self._dirty:
            self._publish()
        if self._logp is not None:  # the last Estimate published is logged even when it came too soon
            self._last_log_ns = max(time.time_ns(), self._last_log_ns)
            self._log_out += self._estimate_log.flush(self._last_log_ns)
            self._forward()

    def _fold_ready_frames(self) -> None:
        """Fold the line frames whose joint states have arrived into the live estimate.

        When the worker keeps up, each frame as soon as it is ready. Behind (messages left waiting), ready
        frames are held until ``_COALESCE_FRAMES`` are ready or the first has been ready ``_COALESCE_S``:
        a fold costs mostly per call (one frame ~2.2 ms, four ~3.2 ms), so one at a time at 5x real time
        (250 a second) the worker fell further and further behind.
        """
        now_ns, ledger = time.time_ns(), self._ledger
        if ledger.n_waiting:
            ledger.place(self._joints.last_stamp, self._joints_needed_after(), now_ns, self.cfg.max_frame_wait)
        if not ledger.n_ready:
            return
        if (self._live is not None and self._behind and ledger.n_ready < _COALESCE_FRAMES
                and (now_ns - ledger.oldest_ready_ns) * 1e-9 < _COALESCE_S):
            return
        # Frames that waited for their joint states past a batch snapshot are in the estimate already when the
        # batch used them or the solver process folded them (the ledger takes those out).
        ready = ledger.take_ready(_MAX_FOLD_FRAMES)
        self._dirty |= ledger.due
        if not ready:
            return
        if self._live is None:  # no line solution yet to fold them into: the next batch solve takes them
            ledger.not_folded(ready, now_ns)
            self._starved = True  # ... as soon as the solver is free (_request_batch_if_due)
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            fold = self._fold(ready)
        except EyesyncError as err:
            with self._lock:
                self._last_error = f"live update: {err}"
            ledger.not_folded(ready, now_ns)
            return
        dt_s, cpu_s = time.perf_counter() - t0, time.thread_time() - c0
        for _ in ready:
            self._frame_update_s.append(dt_s / len(ready))
            self._frame_update_cpu_s.append(cpu_s / len(ready))
        ledger.folded(ready, kept=fold.kept, now_ns=now_ns)
        self._dirty = True

    def _relinearize_live_if_diverged(self) -> None:
        """Another Gauss-Newton pass when the live estimate has moved past ``diverge_sigma`` from its
        linearization point (``IncrementalLine.relinearization_due``: half as many frames again since the last).

        The frames in the live estimate are folded again, linearized at that estimate
        (``IncrementalLine.relinearized``), ``REFOLD_CHUNK`` per pass like a batch answer being taken; the old
        live estimate publishes meanwhile. The early batch solve (``_loop``) follows as soon as the solver is free.
        """
        if (not self.cfg.relinearize_live or self._ledger.adoption is not None or self._live is None
                or not self._live.relinearization_due(self.cfg.diverge_sigma)):
            return
        self._divergence["sigma"] = 0.0  # measured again once the second pass is published
        self._ledger.begin_adoption(self._ledger.batch, payload=_Taking(self._batch, self._live.relinearized()))
        self._divergence["live_relinearizations"] += 1

    def _joints_needed_after(self) -> float:
        """s after a line frame's stamp up to which joint states must have arrived before it is folded."""
        dt = self._live.anchor.state.dt if self._live is not None else 0.0
        n = len(self._joints)
        if n > 10 and abs(n - self._joint_step[0]) >= 100:  # the sampling step, again every 100 states
            last = self._joints.last_stamp
            self._joint_step = (n, joint_step(self._joints.around(last, last, margin=10)[0]))
        return dt + joints_after(self._joint_step[1]) * self._joint_step[1]

    def _ready_at(self) -> float:
        """The joint stamp at which the oldest waiting line frame can be folded (inf: none waits)."""
        return self._ledger.oldest_waiting_stamp + self._joints_needed_after() if self._ledger.n_waiting else np.inf

    def _fold(self, frames: list, live: IncrementalLine | None = None):
        """Fold ledger frames (``frame_ledger.Frame``) into ``live`` (default: the live estimate)."""
        live = self._live if live is None else live
        a = live.anchor
        t = np.array([f.stamp for f in frames]) + a.state.dt
        margin = joints_after(self._joint_step[1]) + 6  # the exposure fit's samples either side, and some
        joints = self._joints.around(float(t.min()), float(t.max()), margin=margin)
        if len(joints[0]) < 12 or joints[0][0] > t.min() or joints[0][-1] < t.max():
            raise EyesyncError("joint states around a line frame fell out of the window")
        return live.fold([f.det for f in frames], joints)

    def _take_batch(self, got: Solved, final: bool = False) -> None:
        """Take a batch answer: its anchor replaces the live estimate once the frames since are folded in.

        The solver process folds in the frames it has when it answers (``Relinearizer``: at 5x real time
        ~200, 30-80 ms of this worker when it did it); the few forwarded since are folded here,
        ``REFOLD_CHUNK`` per worker pass (``_continue_adoption``), while the old live estimate keeps taking
        and publishing new frames. ``final``: the last solve of everything, taken as it is (it skips the
        frames at the very end, as ``eyesync solve`` of the log does).
        """
        self._batch_s.append(got.seconds)
        # Kept until a solve succeeds (last_error is cleared by the next live publish): a failed solve leaves
        # the last good estimate published, and status says why the batch answer is old.
        self._batch_error = got.error
        if got.error is not None:
            with self._lock:
                self._last_error = got.error
            return
        done: set[int] = set()
        if got.refolded is not None and not final:  # the solver process folded those it had already
            live, done = got.refolded.live, set(got.refolded.folded)
        else:
            live = IncrementalLine(got.anchor) if got.anchor is not None else None
        # a newer answer replaces one still being taken
        self._ledger.begin_adoption(_batch_ref(got), done=done, final=final, payload=_Taking(got, live))
        if self._live is None and not final:
            # Nothing live to publish meanwhile: switch at once; the live fold takes the frames left, oldest
            # first (refolding them all here first held a first answer back for seconds at 5x real time).
            self._finish_adoption(requeue=True)
            return
        self._continue_adoption(np.inf if final else _ADOPT_BUDGET_S)

    def _continue_adoption(self, budget_s: float) -> None:
        """Refold frames into the batch answer being taken for at most ``budget_s``, or until a waiting frame's
        joint states are due (``_idle_timeout``: new frames before old ones); switch to it when done. At least
        one chunk a pass; another only when it should end within the budget, judged by the last one's time (a
        chunk of 12 takes 1.2-2.3 ms: checked after each, a 4-ms budget ran to 6 ms, and the frames that came
        meanwhile waited for it)."""
        a = self._ledger.adoption
        if a is None:
            return
        if np.isfinite(budget_s):
            budget_s = min(budget_s, self._idle_timeout())
        taking, t0 = a.payload, time.perf_counter()
        chunk_s = 0.0  # the last chunk's time: a chunk that would end past the budget waits for the next pass
        while a.redo and taking.live is not None:
            t_chunk = time.perf_counter()
            if chunk_s and t_chunk - t0 + chunk_s > budget_s:
                break
            chunk = self._ledger.next_refold(REFOLD_CHUNK)
            try:
                fold = self._fold(chunk, taking.live)
                self._ledger.refolded(chunk, kept=fold.kept)
            except EyesyncError as err:
                with self._lock:
                    self._last_error = f"live update: {err}"
            chunk_s = time.perf_counter() - t_chunk
        taking.work_s += time.perf_counter() - t0
        if a.redo and taking.live is not None:
            return
        self._finish_adoption()

    def _finish_adoption(self, *, requeue: bool = False) -> None:
        """The batch answer being taken replaces the batch answer and the live estimate."""
        taking = self._ledger.adoption.payload
        if taking.got is not self._batch and self._diverged_seen:  # a batch answer (not a live second pass)
            self._divergence["relinearized_after_divergence"] += 1
            self._diverged_seen = False
        self._ledger.finish_adoption(time.time_ns(), requeue=requeue)
        self._batch, self._live = taking.got, taking.live
        self._divergence["sigma"] = 0.0  # a new linearization point: measured again at the next publish
        self._adopt_s.append(taking.work_s)
        self._dirty = True

    def _publish(self) -> None:
        if self._batch is None:
            return
        t0 = time.perf_counter()
        est = self._batch.estimate
        if self._live is not None:
            est = self._live.estimate(est)
            d = self._divergence
            d["sigma"] = self._live.divergence_sigma if self._live.frames else 0.0
            d["max_sigma"] = max(d["max_sigma"], d["sigma"])
            self._diverged_seen |= d["sigma"] > self.cfg.diverge_sigma
        stats = dict(est.get("stats", {}))
        # Counts of what this estimate includes: the batch solve's, plus the line frames folded in since
        # (frames waiting for the next batch solve are not in it yet).
        stats["line_detections"] = (stats.get("line_detections", 0)
                                    + (self._live.frames - self._ledger.live_overlap if self._live else 0))
        stats["live"] = {"frames_folded_since_batch": self._live.frames if self._live else 0,
                         "batch_messages": self._batch.n_messages, "batch_seconds": round(self._batch.seconds, 3)}
        stats["service"] = self._identity()  # which run made it (under stats: live and batch Estimates compare whole)
        est = dict(est, stats=stats)
        payload = _dumps(est)
        now = time.time_ns()
        with self._lock:
            self._latest, self._latest_json, self._last_error = est, payload, None
            # each camera message once, at the first published estimate that includes it
            for t in self._ledger.published():
                self._arrival_to_estimate_s.append((now - t) * 1e-9)
        self._dirty = False
        self._publisher.put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        if self._logp is not None:
            self._last_log_ns = max(now, self._last_log_ns)
            self._log_out += self._estimate_log.offer(est, payload, self._last_log_ns)
        self._publish_s.append(time.perf_counter() - t0)

    # -- answers -----------------------------------------------------------------------------------

    @property
    def latest(self) -> dict | None:
        with self._lock:
            return self._latest

    def status(self) -> dict:
        with self._lock:
            latest = self._latest
            return {
                "robot": self.cfg.robot,
                "service": self._identity(),
                # other runs of a service for this robot live now (each logged as an error when it appeared)
                "other_services": self._second.seen() if self._second is not None else [],
                "received": dict(self._received),
                "accepted": dict(self._accepted),
                "rejected": self.rejections.as_dict(),
                # taken before the Setup, judged when it comes (neither accepted nor rejected yet)
                "held_before_setup": {"joint_states": len(self._early_joints)},
                "dropped_queue_full": self._dropped,
                "queue_depth": self._queue.qsize(),
                "queue_bytes": self._queued_bytes,
                # bytes handed over and not yet taken: by the batch solver (over handover_bytes: overloaded),
                # by the log process (not yet confirmed written; over log_pending_bytes: counted lost)
                "pending_bytes": {"batch": self._relin.pending_bytes if self._relin else 0,
                                  "log": self._logp.pending_bytes if self._logp is not None else 0},
                # publishers seen counting from 0 again (a restarted bridge): a new seq window, data kept
                "publisher_restarts": {t: w.restarts for t, w in self._seqs.items()},
                # Accepted messages the batch solver has not solved with yet (it lags by a solve or more).
                "batch_backlog": (self._relin.forwarded - (self._batch.n_messages if self._batch else 0)
                                  if self._relin else 0),
                "replayed_from_logs": self._replayed,
                "logs_set_aside": self._logs_set_aside,
                # line frames by state; batch solves asked for early because frames were held for one
                "frames": dict(self._ledger.status(time.time_ns()), early_batch_for_held=self._held_early_requests),
                "joint_window": {"size": len(self._joints), "dropped_old": self._joints.dropped_old},
                "frame_update_s": _percentiles(self._frame_update_s.values()),
                "frame_update_cpu_s": _percentiles(self._frame_update_cpu_s.values()),
                "worker": self._worker_time.as_dict(),
                "publish_s": _percentiles(self._publish_s.values()),
                "batch_solve_s": _percentiles(self._batch_s.values()),
                # the worker's time to take a batch answer: the frames since its snapshot folded again
                "batch_adopt_s": _percentiles(self._adopt_s.values()),

                "arrival_to_estimate_s": _percentiles(self._arrival_to_estimate_s.values()),
                # the live estimate's distance from its anchor (sigmas of the anchor, largest of X, dt, dz, da)
                "live_divergence": dict(self._divergence, threshold_sigma=self.cfg.diverge_sigma),
                "last_error": self._last_error,
                "batch_solve_error": self._batch_error,  # the last batch solve's error (None: it succeeded)
                "internal_errors": dict(self._internal_errors),
                # records not logged (write errors, a log process too far behind), each counted once
                "log_errors": self._logp.errors if self._logp is not None else 0,
                "log_last_error": self._logp.last_error if self._logp is not None else None,
                "log_restarts": self._logp.restarts if self._logp is not None else 0,
                "log_pid": self._logp.pid if self._logp is not None else None,
                "not_yet_determined": (latest or {}).get("stats", {}).get("undetermined", {}),
                # what to measure next (from the Estimate alone: no solve here; docs/planning.md)
                "next_views": next_views_advice(latest),
                "log": str(self.log_path) if self.log_path else None,
                "batch_solver_pid": self._relin.pid if self._relin else None,
                # its imports and compiled kernels loaded (~1.6 s after a start): before, solves wait for it
                "batch_solver_ready": bool(self._relin and self._relin.ready),
                # this process's compiled kernels loaded (a thread beside the worker, ~1.3 s after a start)
                "kernels_loaded": self._kernels_loaded.is_set(),
                "worker_scheduling": self._scheduling,  # "SCHED_FIFO 10", "normal", or why not the one asked for
                "zenoh_scheduling": self._zenoh_threads.describe(),  # "SCHED_FIFO 9 (rx-0, ...)", "normal", or why not
                "batch_restarts": self._relin.restarts if self._relin else 0,
                "children_lost": self.lost,
                "worker_cpu_s": _thread_cpu_s(self._worker.native_id if self._worker else None),
            }

    def _identity(self) -> dict:
        """The Estimate's and the status's ``service`` object (its Setup hash once a Setup is in)."""
        setup = self.setup
        if self.identity.setup_sha256 is None and setup is not None:  # the first Setup is kept: hashed once
            self.identity.setup_sha256 = setup_sha256(setup.raw)
        return self.identity.as_dict()

    def _on_estimate_query(self, query) -> None:
        with self._lock:
            payload, err = self._latest_json, self._last_error
        if payload is None:
            # An error reply, JSON like every answer: a client learns at once why there is none (a silent
            # queryable would leave it to time out, indistinguishable from no service at all).
            query.reply_err(json.dumps({"error": err or "no estimate yet: waiting for a Setup and camera data"}).encode(),
                            encoding=zenoh.Encoding.APPLICATION_JSON)
        else:
            query.reply(query.key_expr, payload, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_status_query(self, query) -> None:
        query.reply(query.key_expr, json.dumps(self.status()).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)


class WorkerTime:
    """Where the worker's passes go: seconds per phase, and the passes longer than 5, 10, 20 ms with the
    phase that took most of each (a frame that arrives during a long pass waits for it: the latency tail)."""

    # The order of ``_loop``; "idle": asleep on the camera queue, nothing having come (with the wake-up)
    PHASES = ("idle", "take", "fold", "forward", "publish", "adopt", "batch", "other")
    LONG_MS = (5, 10, 20)

    def __init__(self):
        self.passes = 0
        self.busy = [0.0] * len(self.PHASES)
        self.long = [0] * len(self.LONG_MS)
        self.long_by_phase = [0] * len(self.PHASES)  # passes over LONG_MS[0], by the phase that took most

    def add(self, *seconds: float) -> None:
        """One pass: the seconds of each phase, in ``PHASES`` order (a pass's length leaves out its idle)."""
        self.passes += 1
        total = 0.0
        for i, s in enumerate(seconds):
            self.busy[i] += s
            total += s if i else 0.0
        if total * 1e3 >= self.LONG_MS[0]:
            for i, ms in enumerate(self.LONG_MS):
                self.long[i] += total * 1e3 >= ms
            self.long_by_phase[max(range(1, len(seconds)), key=seconds.__getitem__)] += 1

    def as_dict(self) -> dict:
        return {"passes": self.passes, "busy_s": {p: round(b, 4) for p, b in zip(self.PHASES, self.busy)},
                "passes_over_ms": {str(ms): n for ms, n in zip(self.LONG_MS, self.long)},
                f"passes_over_{self.LONG_MS[0]}_ms_by_phase": {p: n for p, n in zip(self.PHASES, self.long_by_phase) if n}}


class _Recent:
    """The last ``n`` samples in a numpy ring: status percentiles without a copy into an array (a deque
    of 20 000 floats took ~1.6 ms to convert, the GIL held, three of them per status query)."""

    def __init__(self, n: int):
        self._x = np.empty(n)
        self._i = 0
        self._full = False

    def append(self, v: float) -> None:
        self._x[self._i] = v
        self._i += 1
        if self._i == len(self._x):
            self._i, self._full = 0, True

    def __len__(self) -> int:
        return len(self._x) if self._full else self._i

    @property
    def last(self) -> float:
        return float(self._x[self._i - 1])

    def values(self) -> np.ndarray:
        return self._x if self._full else self._x[:self._i]


def _load_kernels_and_freeze(done: threading.Event) -> None:
    """``load_cached``, the live fold's one-call kernel (``frame_fold.prepare``: compiled here, beside the worker,
    the first time on a machine), then ``gc.freeze()`` of what numba made loading them (~80k objects).

    Not ``freeze_heap``'s full collection first: run here, beside the worker, it held the GIL ~40 ms (a quiet
    machine) to free ~10 objects; frozen, those stay (a few hundred bytes, once).
    """
    load_cached()
    try:
        from eyesync.factors.kernels import frame_fold

        seconds = frame_fold.prepare()
        if seconds > 1.0:
            log.info("live fold kernel compiled in %.0f s (cached for the next start)", seconds)
    except Exception as err:  # noqa: BLE001 - an optimisation only: the folds keep the chain of kernels
        log.warning("live fold kernel not compiled (the folds take the chain of kernels): %s", err)
    gc.freeze()
    done.set()


def _dumps(obj: dict) -> bytes:
    """JSON of an Estimate: orjson (~20 us; json.dumps took ~0.2 ms, at up to 250 estimates a second)."""
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    except TypeError:  # a type orjson does not know: the standard encoder says what
        return json.dumps(obj).encode()


def _thread_cpu_s(tid: int | None) -> float | None:
    """CPU seconds (user + system) of thread ``tid`` of this process (Linux), else None."""
    try:
        fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, TypeError):
        return None


def _same_json(payload: bytes, obj: dict) -> bool:
    try:
        return json.loads(payload) == obj
    except (ValueError, UnicodeDecodeError):
        return False


def _percentiles(x: np.ndarray) -> dict | None:
    if len(x) == 0:
        return None
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()),
            "n": int(len(x))}
