"""`sparc edge`: encode every camera frame next to the cameras and publish it on Zenoh.

The contract between robot, edge and server (the sim client codes against it too):

* The robot publishes, per observation, one ``RawFrame`` per camera on
  ``sparc/<robot>/raw/<camera>`` and one ``Obs`` on ``sparc/<robot>/obs`` with the
  same ``seq``; the obs carries the robot state (``STATE_DIM`` float32), the
  instruction, the task, the camera list and the frame size. Edge and server
  both subscribe to obs (both ends need the state: SPARC's mask selector is
  conditioned on it).
* The edge encodes each camera frame of obs ``seq`` with that obs's state, one
  stream encoder per camera (with ``--batch-cameras`` the frames of one observation
  queued together go through a learned codec's transforms as one batch:
  ``codec.streams.encode_cameras``),
  and publishes a ``Frame`` on ``sparc/<robot>/frame/<camera>`` with
  ``obs_seq = seq``, ``capture_ns`` of the raw frame, and in ``timings`` (ms) the
  three the server reads: ``encode_ms`` (the camera's share of the encode call),
  ``capture_to_edge_ms`` (capture -> edge receive) and
  ``capture_to_send_ms`` (capture -> publish; the server subtracts it from its own
  receive time to get the network time). The codec's own stages stay off the wire
  (on a thin uplink they cost more bytes than SPARC's bitstream; `sparc bench codec`
  measures them); ``edge_wait_ms`` (receive -> encode start: pairing and queueing)
  goes into the edge's own telemetry. ``Frame.seq`` stays the codec stream's own
  number, used by ``depends_on``.
* The server answers each observation on ``sparc/<robot>/actions`` with
  ``Actions`` (``obs_seq = seq``) or, when it gave up on that observation (a frame
  lost, undecodable or refused, a refresh pending, ...), with one ``ObsDropped``
  naming the reason; the robot takes both on that key and re-observes at once on a
  notice for the observation in flight (``server/daemon.py``, ``sim_client/daemon.py``).
* The edge serves ``Control(kind="refresh")`` on ``sparc/<robot>/control``: the
  next frame of that camera (every camera when ``camera == ""``) decodes on its
  own. It also refreshes every stream when a server's liveliness token appears
  (a restarted server has no memory), and counts servers lost and joined.
* With ``--source opencv`` frames come from ``cv2.VideoCapture`` instead (edge.sources),
  whose watchdog reports and restarts a camera that died or stalled.
* A frame captured more than ``--max-frame-age-s`` ago is never encoded: a raw
  frame that old is rejected (``rejected.raw.stale``), one that aged waiting for
  the encoder is dropped (``dropped.stale.<cam>``), an opencv camera without a
  fresh frame gives none (``dropped.no_frame.<cam>``).
  With ``--state-source zenoh`` each Obs from the robot takes the newest frame of
  every camera; with ``--state-source none`` (no robot state source exists) the
  edge publishes its own Obs at ``--capture-fps`` with a zero state, the
  configured task and instruction, so a server can run on cameras alone.

Bad input on any topic (raw, obs, control) is rejected with a logged reason and a
``rejected.<topic>.<reason>`` counter; the daemon keeps serving. An encoder error of
any type drops that frame (``encode_errors.<cam>``; one no typed handler expects is
also logged with its traceback and counted as ``errors.encode.<reason>``) and the
camera's next frame is a refresh frame. The edge
declares the liveliness token ``sparc/<robot>/alive/edge`` and publishes its
telemetry on ``sparc/<robot>/telemetry``.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time

import numpy as np

from codec.api import CodecError, StreamEncoder
from codec.streams import encode_cameras, open_encoders
from edge.pairing import Job, Pairer
from edge.sources import OpenCVSource, SourceError
from sparc_stream import keys, session, wire
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.daemon_config import EdgeConfig
from sparc_stream.runtime import (
    Supervisor,
    handle_signals,
    reject,
    set_torch_threads,
    unexpected,
)
from sparc_stream.session import MessagePublisher, SessionError
from sparc_stream.telemetry import Metrics
from sparc_stream.types import STATE_DIM

log = logging.getLogger(__name__)

JOBS_PER_CAMERA = 2  # frames waiting for the encoder; beyond that the oldest is dropped
EXPIRE_EVERY_S = 0.1


class EdgeDaemon:
    """Subscriptions, the encoder thread and the publishers of one edge (main() wires it)."""

    def __init__(self, cfg: EdgeConfig, zsession, encoders: dict[str, StreamEncoder],
                 metrics: Metrics, frames: OpenCVSource | None = None) -> None:
        self.cfg = cfg
        self.metrics = metrics
        self._session = zsession
        self._encoders = encoders
        self._frames = frames
        self._pairer = Pairer(cfg.max_pending_s)
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._jobs: collections.deque[Job] = collections.deque()
        self._refresh: set[str] = set()  # cameras whose next frame must be a refresh frame
        self._servers: set[keys.Key] = set()  # liveliness keys of the servers up now
        self._undeclare: list = []

    # ------------------------------------------------------------------ wiring

    def start(self, supervisor: Supervisor) -> None:
        cfg, zs, m = self.cfg, self._session, self.metrics
        self._frame_pubs = {c: MessagePublisher(zs, keys.frame(cfg.robot, c), m)
                            for c in cfg.cameras}
        self._telemetry_pub = MessagePublisher(zs, keys.telemetry(cfg.robot), m)
        self._undeclare += [*self._frame_pubs.values(), self._telemetry_pub]
        self._undeclare.append(session.subscribe(zs, keys.control(cfg.robot), self.on_control, m))
        if cfg.state_source == "zenoh":
            self._undeclare.append(session.subscribe(zs, keys.obs(cfg.robot), self.on_obs, m))
        else:
            self._obs_pub = MessagePublisher(zs, keys.obs(cfg.robot), m)
            self._undeclare.append(self._obs_pub)
            supervisor.start("edge-clock", self._clock_loop)
        if cfg.source == "zenoh":
            for cam in cfg.cameras:
                self._undeclare.append(
                    session.subscribe(zs, keys.raw(cfg.robot, cam), self.on_raw, m))
        self._undeclare.append(session.watch_alive(
            zs, keys.liveliness(cfg.robot, "server"), self.on_server_alive))
        supervisor.start("edge-encoder", self._encode_loop)
        supervisor.start("edge-telemetry", self._telemetry_loop)
        # Declared last: a sim waiting for the edge's token finds it ready to receive.
        self._undeclare.append(session.declare_alive(zs, cfg.robot, "edge"))
        log.info("edge for robot %s up: cameras %s, source %s, state from %s", cfg.robot,
                 list(cfg.cameras), cfg.source, cfg.state_source)

    def close(self) -> None:
        for item in reversed(self._undeclare):
            (item.close if isinstance(item, MessagePublisher) else item.undeclare)()
        self._undeclare.clear()

    # ------------------------------------------------------------------ receiving

    def on_obs(self, obs: wire.Obs, key: keys.Key) -> None:
        if not self._obs_ok(obs, keys.obs(key.robot)):
            return
        now, now_ns = time.perf_counter(), time.time_ns()
        if self._frames is not None:
            self._enqueue(self._capture_jobs(obs, now, now_ns))
            return
        with self._lock:
            jobs = self._pairer.add_obs(obs, now)
        self._enqueue(jobs)

    def on_raw(self, raw: wire.RawFrame, key: keys.Key) -> None:
        cfg, where = self.cfg, keys.raw(key.robot, key.camera)
        if raw.camera not in cfg.cameras:
            reject(self.metrics, "raw", "camera", where,
                   f"camera {raw.camera!r} is not one of this edge's {list(cfg.cameras)}")
            return
        if raw.image.shape[:2] != (cfg.image_height, cfg.image_width):
            reject(self.metrics, "raw", "size", where,
                   f"frame of {raw.image.shape[0]}x{raw.image.shape[1]}, this edge encodes "
                   f"{cfg.image_height}x{cfg.image_width} (--image-height/--image-width)")
            return
        now, now_ns = time.perf_counter(), time.time_ns()
        if raw.capture_ns:
            self.metrics.observe("capture_to_edge_ms", (now_ns - raw.capture_ns) / 1e6)
        if now_ns - raw.capture_ns > cfg.max_frame_age_s * 1e9:
            reject(self.metrics, "raw", "stale", where,
                   f"frame {raw.seq} was captured {(now_ns - raw.capture_ns) / 1e9:.3g} s ago, "
                   f"over --max-frame-age-s {cfg.max_frame_age_s}")
            return
        with self._lock:
            job = self._pairer.add_raw(raw, now, now_ns)
        if job is not None:
            self._enqueue([job])

    def on_control(self, ctl: wire.Control, key: keys.Key) -> None:
        cams = self.cfg.cameras if ctl.camera == "" else (ctl.camera,)
        if ctl.camera and ctl.camera not in self.cfg.cameras:
            reject(self.metrics, "control", "camera", keys.control(key.robot),
                   f"refresh for camera {ctl.camera!r}, not one of {list(self.cfg.cameras)}")
            return
        with self._lock:
            self._refresh.update(cams)
        for cam in cams:
            self.metrics.count(f"refresh_requested.{cam}")
        log.info("refresh of %s requested (%s; last good frame %d)", ctl.camera or "all cameras",
                 ctl.reason, ctl.last_good_seq)

    def on_server_alive(self, key: keys.Key, alive: bool) -> None:
        if not alive:
            with self._lock:
                self._servers.discard(key)
            self.metrics.count("server_lost")
            log.warning("server of robot %s went away", key.robot)
            return
        # A new server holds no stream memory: start every stream afresh for it.
        self.metrics.count("server_joined")
        with self._lock:
            self._servers.add(key)
            self._refresh.update(self.cfg.cameras)
        log.info("server of robot %s is up; refreshing every stream", key.robot)

    def _obs_ok(self, obs: wire.Obs, where: str) -> bool:
        cfg = self.cfg
        unknown = [c for c in obs.cameras if c not in cfg.cameras]
        if unknown:
            why, reason = (f"obs {obs.seq} names cameras {unknown} this edge does not "
                           "serve"), "camera"
        elif (obs.height, obs.width) != (cfg.image_height, cfg.image_width):
            why, reason = (f"obs {obs.seq} is {obs.height}x{obs.width}, this edge encodes "
                           f"{cfg.image_height}x{cfg.image_width}"), "size"
        elif obs.state.shape != (STATE_DIM,):
            why, reason = (f"obs {obs.seq} has a state of {obs.state.shape[0]} entries, "
                           f"expected {STATE_DIM}"), "state"
        else:
            return True
        reject(self.metrics, "obs", reason, where, why)
        return False

    def _capture_jobs(self, obs: wire.Obs, now: float, now_ns: int) -> list[Job]:
        jobs = []
        for cam in obs.cameras:
            got = self._frames.latest(cam)
            if got is None:
                self.metrics.drop(f"no_frame.{cam}")
                continue
            self.metrics.observe("capture_to_edge_ms", (now_ns - got.capture_ns) / 1e6)
            jobs.append(Job(cam, got.image, got.capture_ns, now_ns, now, obs))
        return jobs

    def _enqueue(self, jobs: list[Job]) -> None:
        if not jobs:
            return
        limit = JOBS_PER_CAMERA * len(self.cfg.cameras)
        with self._wake:
            for job in jobs:
                if len(self._jobs) >= limit:
                    # The encoder is behind: the oldest frame is worth least. The encoder
                    # never saw it, so the stream stays consistent; the server drops that obs.
                    self.metrics.drop(f"frame.{self._jobs.popleft().camera}")
                self._jobs.append(job)
            self._wake.notify()

    # ------------------------------------------------------------------ threads

    def _encode_loop(self, stop: threading.Event) -> None:
        next_expire = time.perf_counter()
        while not stop.is_set():
            with self._wake:
                self._wake.wait_for(lambda: self._jobs or stop.is_set(), timeout=EXPIRE_EVERY_S)
                jobs = self._take_observation()
            if jobs:
                self._encode(jobs)
            if time.perf_counter() >= next_expire:
                self._expire()
                next_expire = time.perf_counter() + EXPIRE_EVERY_S

    def _take_observation(self) -> list[Job]:
        """The oldest queued job, and with ``--batch-cameras`` those queued with it for the
        same observation, one per camera: they go through the encoder's transforms as one
        batch. Call locked."""
        if not self._jobs:
            return []
        jobs = [self._jobs.popleft()]
        while (self.cfg.batch_cameras and self._jobs
               and self._jobs[0].obs.seq == jobs[0].obs.seq
               and self._jobs[0].camera not in {j.camera for j in jobs}):
            jobs.append(self._jobs.popleft())
        return jobs

    def _encode(self, jobs: list[Job]) -> None:
        m = self.metrics
        fresh = []
        for job in jobs:
            if time.time_ns() - job.capture_ns > self.cfg.max_frame_age_s * 1e9:
                # It aged waiting for the encoder; the encoder never saw it: the stream holds.
                m.drop(f"stale.{job.camera}")
            else:
                fresh.append(job)
        if not fresh:
            return
        with self._lock:
            refresh = {j.camera for j in fresh} & self._refresh
            self._refresh -= refresh
            unheard = not self._servers
        for cam in refresh:
            self._encoders[cam].request_refresh()  # only this thread touches the encoders
        # Received arrays are read-only views of the message; torch wants writable ones.
        images = {j.camera: np.array(j.image) for j in fresh}
        state = np.array(fresh[0].obs.state)
        t0 = time.perf_counter()
        frames = encode_cameras(self._encoders, images, state)
        encode_ms = (time.perf_counter() - t0) * 1e3 / len(fresh)  # each camera's share
        for job in fresh:
            got = frames[job.camera]
            if isinstance(got, Exception):
                self._encode_error(job, got)
            else:
                self._publish(job, got, encode_ms, t0, unheard, job.camera in refresh)

    def _encode_error(self, job: Job, e: Exception) -> None:
        """The message boundary: an encoder error drops that frame, logged and counted."""
        cam = job.camera
        n = self.metrics.count(f"encode_errors.{cam}")
        if not isinstance(e, CodecError):  # a library's own error: counted by its type too
            unexpected(self.metrics, "encode", f"robot {self.cfg.robot} camera {cam} obs "
                       f"{job.obs.seq}", e)
        elif n <= 10 or n % 1000 == 0:
            log.warning("camera %s: frame of obs %d not encoded (%d so far): %s", cam,
                        job.obs.seq, n, e)
        with self._lock:
            self._refresh.add(cam)  # the encoder may hold half an update: start afresh

    def _publish(self, job: Job, frame: wire.Frame, encode_ms: float, t0: float,
                 unheard: bool, refresh: bool) -> None:
        cam, m = job.camera, self.metrics
        timings = {"encode_ms": encode_ms}
        if job.capture_ns:
            timings["capture_to_edge_ms"] = (job.received_ns - job.capture_ns) / 1e6
            timings["capture_to_send_ms"] = (time.time_ns() - job.capture_ns) / 1e6
        frame = dataclasses.replace(frame, robot=self.cfg.robot, camera=cam,
                                    capture_ns=job.capture_ns, obs_seq=job.obs.seq,
                                    timings=timings)
        nbytes = self._frame_pubs[cam].put(frame)
        m.observe("encode_ms", timings["encode_ms"])
        m.observe("edge_wait_ms", (t0 - job.received) * 1e3)
        m.observe(f"frame_bytes.{cam}", nbytes)
        m.count(f"encoded.{cam}")
        if unheard:
            m.count(f"sent_without_server.{cam}")  # the gap a server restart leaves
        if frame.refresh:
            m.count(f"refresh_frames.{cam}")
        if refresh:
            m.count(f"refresh_served.{cam}")

    def _expire(self) -> None:
        with self._lock:
            self._pairer.expire(time.perf_counter())
            dropped = dict(self._pairer.dropped)
            self._pairer.dropped.clear()
        for what, n in dropped.items():
            self.metrics.drop(what, n)

    def _clock_loop(self, stop: threading.Event) -> None:
        """--state-source none: the edge's own observations, a zero state, at --capture-fps."""
        cfg = self.cfg
        seq = time.time_ns() // 1000  # as the sim does: a restarted edge keeps counting up
        period, due = 1.0 / cfg.capture_fps, time.perf_counter()
        state = np.zeros(STATE_DIM, np.float32)
        while not stop.is_set():
            obs = wire.Obs(seq=seq, capture_ns=time.time_ns(), robot=cfg.robot, task=cfg.task,
                           instruction=cfg.instruction, state=state, cameras=cfg.cameras,
                           height=cfg.image_height, width=cfg.image_width)
            self._obs_pub.put(obs)
            self._enqueue(self._capture_jobs(obs, time.perf_counter(), time.time_ns()))
            seq += 1
            due += period
            stop.wait(max(0.0, due - time.perf_counter()))

    def _telemetry_loop(self, stop: threading.Event) -> None:
        while not stop.wait(self.cfg.telemetry_period_s):
            self._telemetry_pub.put(self.metrics.snapshot())


def main(cfg: EdgeConfig, stop: threading.Event | None = None) -> int:
    """Run the edge until ``stop`` is set (or SIGINT/SIGTERM); 0 on a clean exit."""
    stop = stop or threading.Event()
    try:
        cfg.validate()
        encoders = open_encoders(cfg.codec, cfg.cameras, cfg.codec_options, cfg.codec_weights)
    except (ConfigError, CodecError) as e:
        log.error("edge: %s", e)
        return 2
    set_torch_threads(cfg.threads)
    metrics = Metrics(f"edge:{cfg.robot}")
    frames = None
    supervisor = Supervisor(stop)
    with handle_signals(stop):
        try:
            if cfg.source == "opencv":
                frames = OpenCVSource(cfg.cameras, cfg.opencv_sources, cfg.image_height,
                                      cfg.image_width, metrics, loop=cfg.opencv_loop,
                                      max_age_s=cfg.max_frame_age_s)
                frames.start()
            with session.open_session(cfg.zenoh) as zs:
                daemon = EdgeDaemon(cfg, zs, encoders, metrics, frames)
                try:
                    daemon.start(supervisor)
                    while not stop.wait(0.2):  # a bounded wait: signals are handled promptly
                        pass
                finally:
                    supervisor.join()
                    daemon.close()
        except (SourceError, SessionError, ConfigError) as e:
            log.error("edge: %s", e)
            return 2
        finally:
            if frames is not None:
                frames.close()
    log.info("edge stopped: %s", metrics.counters())
    return 1 if supervisor.failed else 0


def add_arguments(parser) -> None:
    add_dataclass_arguments(parser, EdgeConfig)


def run(args) -> int:
    try:
        cfg = dataclass_from_args(EdgeConfig, args)
    except ConfigError as e:
        log.error("edge: %s", e)
        return 2
    return main(cfg)
