"""`sparc server`: decode the edge's frames, run the policy, publish action chunks.

See ``edge/daemon.py`` for the contract between robot, edge and server. Here:

* Zenoh callbacks only check and hand over: obs and frames go to the decode
  thread's inbox. The decode thread assembles frames and observations by obs
  seq (``server.assembler``) and decodes each camera's frames in stream order,
  one stream decoder per camera holding its memory, with the robot state of
  the frame's observation.
* A complete observation goes to the policy thread through a slot of size one
  (``serving.LatestSlot``): a newer one replaces an older one not yet started
  (``dropped.obs_superseded``), so the policy always runs on the newest
  observation and there is never a backlog.
* Actions on ``sparc/<robot>/actions`` answer ``obs_seq``; their ``timings`` hold,
  per camera ``<cam>``: ``capture_to_edge_ms.<cam>``, ``encode_ms.<cam>``,
  ``network_ms.<cam>`` (edge publish -> server receive; across hosts it includes
  the clock offset), ``decode_ms.<cam>``, ``wire_bytes.<cam>`` (the frame message),
  ``payload_bytes.<cam>`` and ``latent_bytes.<cam>`` (y + z, the paper's bpp
  figure); and ``assemble_ms`` (first frame -> complete), ``queue_wait_ms``,
  ``policy_ms``, ``server_ms`` (first frame -> publish), ``capture_to_actions_ms``.
* An observation the server gives up on gets, instead of actions, one
  ``ObsDropped`` on the same ``sparc/<robot>/actions`` key (at most one per obs seq;
  ``reason`` one of ``wire.DROP_REASONS``, counted as ``told_dropped.<reason>``): a
  frame of it did not decode or was refused, its frames are overdue
  (``--frames-overdue-s``, or three times the slowest recent completion: a frame
  lost on the way), its obs message was lost, a later one completed first, it timed
  out (``--max-obs-age-s``), a newer one superseded it, the obs was refused on
  arrival, or the policy gave no actions. The robot then observes again at once
  instead of waiting out its own timeout.
* A stream gap, a coding-state mismatch or a corrupt payload is counted
  (``decode_errors.<cam>.<kind>``, ``gaps.frame.<cam>``), logged, the frame
  dropped and a refresh asked of the edge on ``sparc/<robot>/control`` (at most
  once per ``--refresh-interval-s`` per camera); that camera's frames are
  dropped until its next refresh frame decodes. So are frames that waited longer
  than ``--max-obs-age-s`` for the decoder (``dropped.stale.<cam>``): an overloaded
  server skips ahead instead of building a backlog. An observation one of whose
  frames was captured more than ``--max-frame-age-s`` before it (a frozen camera;
  both capture times come from the robot host) is refused after decoding
  (``refused.stale_camera.<cam>``). A frame of another codec, model
  or weights is refused (``refused.model_mismatch.<cam>``), the reason logged
  once per ``--mismatch-log-every``.
* Bad input on every topic (obs, frame) is rejected with a logged reason and a
  ``rejected.<topic>.<reason>`` counter; frames and observations over the deployment's
  limits (``--max-image-side``, ``--max-payload-bytes``) are refused before anything
  is decoded, and the decode thread's inbox holds at most ``--inbox-bytes``. An error
  no typed handler expects (a library's RuntimeError inside a decoder or the policy)
  is caught at that message's boundary, logged with robot, camera and seq, counted
  (``errors.<stage>.<reason>``) and the message dropped: the daemon serves on. The
  server declares the liveliness token ``sparc/<robot>/alive/server`` and publishes
  telemetry periodically.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import numpy as np

from codec.api import (
    CodecError,
    CorruptPayload,
    ModelMismatch,
    StateMismatch,
    StreamDecoder,
    StreamGap,
)
from codec.streams import decode_cameras, open_decoders
from server.assembler import LOST_OBS_AFTER_S, Arrival, Assembler, Complete
from server.policy.base import Policy, PolicyError
from server.recording import ServerRecorder
from server.serving import LatestSlot, check_cameras, load_serving_policy
from sparc_stream import keys, session, wire
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.inbox import ByteInbox, approx_bytes
from sparc_stream.runtime import (
    Supervisor,
    handle_signals,
    reject,
    set_torch_threads,
    unexpected,
)
from sparc_stream.session import MessagePublisher, SessionError
from sparc_stream.telemetry import Metrics
from sparc_stream.types import STATE_DIM, Observation

log = logging.getLogger(__name__)

EXPIRE_EVERY_S = 0.1
NOTIFIED_MEMORY = 1024  # obs seqs remembered as told dropped (at most one notice each)
STREAM_ERRORS = ((StreamGap, "stream_gap"), (StateMismatch, "state_mismatch"),
                 (CorruptPayload, "corrupt"), (CodecError, "codec_error"),
                 (Exception, "unexpected"))


class ServerDaemon:
    """Subscriptions, the decode and policy threads and the publishers of one server."""

    def __init__(self, cfg: ServerConfig, zsession, decoders: dict[str, StreamDecoder],
                 policy: Policy, metrics: Metrics, recorder: ServerRecorder | None = None) -> None:
        self.cfg = cfg
        self.metrics = metrics
        self.policy = policy
        self.server_id = cfg.resolved_server_id()
        self._session = zsession
        self._decoders = decoders
        self._assembler = Assembler(cfg.cameras, cfg.max_obs_age_s, cfg.frames_overdue_s)
        self._inbox = ByteInbox(cfg.inbox_bytes)  # (kind, payload) from the Zenoh callbacks
        self._slot = LatestSlot()
        self._broken: dict[str, str] = {}  # camera -> why, until its next refresh frame
        self._asked: dict[str, float] = {}  # camera -> perf_counter of the last refresh request
        self._last_good: dict[str, int] = {}  # camera -> last frame seq decoded
        self._undeclare: list = []
        self._recorder = recorder  # --rerun
        self._notified: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._notified_lock = threading.Lock()  # the Zenoh, decode and policy threads tell

    # ------------------------------------------------------------------ wiring

    def start(self, supervisor: Supervisor) -> None:
        cfg, zs, m = self.cfg, self._session, self.metrics
        self._actions_pub = MessagePublisher(zs, keys.actions(cfg.robot), m)
        self._control_pub = MessagePublisher(zs, keys.control(cfg.robot), m)
        self._telemetry_pub = MessagePublisher(zs, keys.telemetry(cfg.robot), m)
        self._undeclare += [self._actions_pub, self._control_pub, self._telemetry_pub]
        self._undeclare.append(session.subscribe(zs, keys.obs(cfg.robot), self.on_obs, m))
        self._undeclare.append(zs.declare_subscriber(keys.all_frames(cfg.robot),
                                                     self._frame_sample))
        supervisor.start("server-decode", self._decode_loop)
        supervisor.start("server-policy", self._policy_loop)
        supervisor.start("server-telemetry", self._telemetry_loop)
        # Declared last: the edge refreshes every stream when this token appears.
        self._undeclare.append(session.declare_alive(zs, cfg.robot, "server"))
        log.info("server %s for robot %s up: cameras %s, policy %s", self.server_id, cfg.robot,
                 list(cfg.cameras), getattr(self.policy, "model_id", type(self.policy).__name__))

    def close(self) -> None:
        for item in reversed(self._undeclare):
            (item.close if isinstance(item, MessagePublisher) else item.undeclare)()
        self._undeclare.clear()

    # ------------------------------------------------------------------ receiving

    def _frame_sample(self, sample) -> None:
        # Our own callback around decode_sample: the frame's size on the wire and its
        # arrival time go into the timings.
        received_ns, received = time.time_ns(), time.perf_counter()
        data = sample.payload.to_bytes()
        got = session.decode_sample(str(sample.key_expr), data, self.metrics)
        if got is not None:
            frame, key = got
            session.guarded(self.metrics, "frame", str(sample.key_expr), self.on_frame, frame,
                            key, Arrival(frame, received_ns, received, len(data)))

    def on_frame(self, frame: wire.Frame, key: keys.Key, arrival: Arrival) -> None:
        where, cfg = keys.frame(key.robot, key.camera), self.cfg
        if max(frame.height, frame.width) > cfg.max_image_side:
            reject(self.metrics, "frame", "size", where, f"frame {frame.seq} is "
                   f"{frame.height}x{frame.width}, over --max-image-side {cfg.max_image_side}")
        elif len(frame.payload) > cfg.max_payload_bytes:
            reject(self.metrics, "frame", "oversized", where, f"frame {frame.seq} carries "
                   f"{len(frame.payload)} payload bytes, over --max-payload-bytes "
                   f"{cfg.max_payload_bytes}")
        elif key.camera not in self.cfg.cameras:
            reject(self.metrics, "frame", "camera", where,
                   f"camera {key.camera!r} is not one of this server's {list(self.cfg.cameras)}")
        elif frame.obs_seq < 0:
            reject(self.metrics, "frame", "field", where,
                   f"frame {frame.seq} names no observation (obs_seq={frame.obs_seq})")
        else:
            self._hand_over(("frame", key.camera, arrival), arrival.wire_bytes)

    def on_obs(self, obs: wire.Obs, key: keys.Key) -> None:
        where = keys.obs(key.robot)
        unknown = [c for c in obs.cameras if c not in self.cfg.cameras]
        missing = [c for c in self.policy.cameras if c not in obs.cameras]
        if unknown:
            reason, why = "camera", f"obs {obs.seq} names cameras {unknown} this server does " \
                "not decode"
        elif missing:
            reason, why = "camera", f"obs {obs.seq} lacks cameras {missing} that the policy reads"
        elif obs.state.shape != (STATE_DIM,):
            reason, why = "state", (f"obs {obs.seq} has a state of {obs.state.shape[0]} "
                                    f"entries, expected {STATE_DIM}")
        elif max(obs.height, obs.width) > self.cfg.max_image_side:
            reason, why = "size", (f"obs {obs.seq} is {obs.height}x{obs.width}, over "
                                   f"--max-image-side {self.cfg.max_image_side}")
        else:
            self._hand_over(("obs", obs, time.perf_counter()), approx_bytes(obs))
            return
        reject(self.metrics, "obs", reason, where, why)
        self._tell_dropped(obs.seq, "refused")

    def _hand_over(self, item: tuple, nbytes: int) -> None:
        if self._inbox.put(item, nbytes):
            # The decoder is far behind; a dropped frame shows up as a gap and a refresh.
            self.metrics.drop(f"inbox.{item[0]}")

    # ------------------------------------------------------------------ decoding

    def _decode_loop(self, stop: threading.Event) -> None:
        next_expire = time.perf_counter()
        while not stop.is_set():
            # A queue blocked by a lost observation is given up within LOST_OBS_AFTER_S:
            # poll at that grain while one is.
            wait = LOST_OBS_AFTER_S / 3 if self._assembler.blocked() else EXPIRE_EVERY_S
            item = self._inbox.get(timeout=wait)
            if item is not None and item[0] == "obs":
                self._assembler.add_obs(item[1], item[2])
            elif item is not None:
                self._assembler.add_frame(item[1], item[2])
            while ready := self._next_ready(time.perf_counter()):
                self._decode(ready)
            if time.perf_counter() >= next_expire:
                self._expire()
                next_expire = time.perf_counter() + EXPIRE_EVERY_S
            for seq, reason in self._assembler.gave_up:
                self._tell_dropped(seq, reason)
            self._assembler.gave_up.clear()

    def _next_ready(self, now: float) -> list[tuple[str, Arrival, wire.Obs]]:
        """The next frame to decode, or with ``--batch-cameras`` every frame of its
        observation that is here."""
        if self.cfg.batch_cameras:
            return self._assembler.next_observation(now)
        one = self._assembler.next_decodable(now)
        return [one] if one is not None else []

    def _decode(self, ready: list[tuple[str, Arrival, wire.Obs]]) -> None:
        """Frames of one observation: checked one by one, decoded together (as one batch
        of a learned codec's synthesis: ``codec.streams.decode_cameras``), each camera's
        outcome handled on its own."""
        ready = [r for r in ready if self._decodable(*r)]
        if not ready:
            return
        obs = ready[0][2]
        t0 = time.perf_counter()
        # A writable copy: the received state is a read-only view and torch warns on it.
        images = decode_cameras(self._decoders, {cam: a.frame for cam, a, _ in ready},
                                np.array(obs.state))
        decode_ms = (time.perf_counter() - t0) * 1e3 / len(ready)  # each camera's share
        for cam, arrival, _ in ready:
            self._decoded(cam, arrival, obs, images[cam], decode_ms)

    def _decodable(self, cam: str, arrival: Arrival, obs: wire.Obs) -> bool:
        frame = arrival.frame
        if (frame.height, frame.width) != (obs.height, obs.width):
            reject(self.metrics, "frame", "size", keys.frame(self.cfg.robot, cam),
                   f"frame {frame.seq} is {frame.height}x{frame.width}, its obs {obs.seq} "
                   f"says {obs.height}x{obs.width}")
            self._assembler.failed(frame.obs_seq)
            return False
        if cam in self._broken and not frame.refresh:
            self.metrics.drop(f"awaiting_refresh.{cam}")
            self._assembler.failed(frame.obs_seq, "awaiting_refresh")
            self._ask_refresh(cam, self._broken[cam], frame.seq)
            return False
        if time.perf_counter() - arrival.received > self.cfg.max_obs_age_s:
            self._stale(cam, frame)
            return False
        return True

    def _decoded(self, cam: str, arrival: Arrival, obs: wire.Obs,
                 image: np.ndarray | Exception, decode_ms: float) -> None:
        frame = arrival.frame
        if isinstance(image, ModelMismatch):
            self._refuse(cam, frame, image)
            return
        if isinstance(image, CodecError):
            self._stream_error(cam, frame, image)
            return
        if isinstance(image, Exception):  # the message boundary: logged, counted, dropped
            unexpected(self.metrics, "decode", f"robot {self.cfg.robot} camera {cam} frame "
                       f"{frame.seq} (obs {frame.obs_seq})", image)
            self._decoders[cam].reset()  # its state is unknown now: start afresh at a refresh
            self._stream_error(cam, frame, image)
            return
        if self._broken.pop(cam, None) is not None:
            self.metrics.count(f"resumed.{cam}")
            log.info("camera %s resumed at refresh frame %d", cam, frame.seq)
        self._last_good[cam] = frame.seq
        self.metrics.count(f"decoded.{cam}")
        if obs.capture_ns - frame.capture_ns > self.cfg.max_frame_age_s * 1e9:
            self._stale_camera(cam, frame, obs)
            return
        if self._recorder is not None:
            self._recorder.decoded(cam, self._decoders[cam], frame, image, decode_ms)
        timings = self._frame_timings(cam, arrival, decode_ms)
        done = self._assembler.decoded(cam, frame.obs_seq, image, timings, time.perf_counter())
        if done is not None:
            self.metrics.count("observations_complete")
            superseded = self._slot.put(done)
            if superseded is not None:
                self.metrics.drop("obs_superseded")
                self._tell_dropped(superseded.obs.seq, "superseded")

    def _frame_timings(self, cam: str, arrival: Arrival, decode_ms: float) -> dict[str, float]:
        frame, m = arrival.frame, self.metrics
        out = {f"decode_ms.{cam}": decode_ms, f"wire_bytes.{cam}": float(arrival.wire_bytes),
               f"payload_bytes.{cam}": float(len(frame.payload)),
               f"latent_bytes.{cam}": float(frame.latent_bytes)}
        for name in ("capture_to_edge_ms", "encode_ms"):
            if name in frame.timings:
                out[f"{name}.{cam}"] = frame.timings[name]
                m.observe(name, frame.timings[name])
        sent = frame.timings.get("capture_to_send_ms")
        if sent is not None and frame.capture_ns:
            network = (arrival.received_ns - frame.capture_ns) / 1e6 - sent
            out[f"network_ms.{cam}"] = network
            m.observe("network_ms", network)
        m.observe("decode_ms", decode_ms)
        m.observe("wire_bytes", arrival.wire_bytes)
        m.observe("latent_bytes", frame.latent_bytes)
        return out

    def _stream_error(self, cam: str, frame: wire.Frame, e: Exception) -> None:
        kind = next(name for cls, name in STREAM_ERRORS if isinstance(e, cls))
        self.metrics.count(f"decode_errors.{cam}.{kind}")
        if kind == "stream_gap":
            last = self._last_good.get(cam)
            missing = frame.depends_on[0] - last if frame.depends_on and last is not None else 0
            self.metrics.gap(f"frame.{cam}", missing)
        first = cam not in self._broken
        self._broken[cam] = kind
        self._assembler.failed(frame.obs_seq)
        (log.warning if first else log.debug)(
            "camera %s: frame %d (obs %d) dropped, %s: %s; asking for a refresh", cam, frame.seq,
            frame.obs_seq, kind, e)
        self._ask_refresh(cam, kind, frame.seq)

    def _stale(self, cam: str, frame: wire.Frame) -> None:
        # The decoder is behind by more than max_obs_age_s: rather than a backlog that only
        # grows, skip the old frames and restart the stream at a refresh frame (frames that
        # wait for one are dropped without decoding, so the backlog drains fast).
        n = self.metrics.count(f"dropped.stale.{cam}")
        self._assembler.failed(frame.obs_seq, "stale")
        if frame.refresh:
            return  # a P-frame after it meets a gap, which asks for the refresh
        if cam not in self._broken and (n <= 10 or n % 1000 == 0):
            log.warning("camera %s: decoding is over %.1f s behind; skipping to a refresh frame "
                        "(%d stale frames so far)", cam, self.cfg.max_obs_age_s, n)
        self._broken[cam] = "stale"
        self._ask_refresh(cam, "stale", frame.seq)

    def _stale_camera(self, cam: str, frame: wire.Frame, obs: wire.Obs) -> None:
        # Decoded, for the stream's memory; but a frozen camera must not reach the policy.
        n = self.metrics.count(f"refused.stale_camera.{cam}")
        self._assembler.failed(frame.obs_seq, "stale_camera")
        if n <= 10 or n % 1000 == 0:
            log.warning("camera %s: frame %d was captured %.3g s before obs %d, over "
                        "--max-frame-age-s %s: observation refused (%d so far)", cam, frame.seq,
                        (obs.capture_ns - frame.capture_ns) / 1e9, obs.seq,
                        self.cfg.max_frame_age_s, n)

    def _ask_refresh(self, cam: str, why: str, seq: int) -> None:
        now = time.perf_counter()
        if now - self._asked.get(cam, -np.inf) < self.cfg.refresh_interval_s:
            return
        self._asked[cam] = now
        self._control_pub.put(wire.Control(
            robot=self.cfg.robot, camera=cam, kind="refresh", reason=f"{why} at frame {seq}",
            last_good_seq=self._last_good.get(cam, -1)))
        self.metrics.count(f"refresh_requested.{cam}")

    def _refuse(self, cam: str, frame: wire.Frame, e: ModelMismatch) -> None:
        n = self.metrics.count(f"refused.model_mismatch.{cam}")
        self._assembler.failed(frame.obs_seq, "model_mismatch")
        if n == 1 or n % self.cfg.mismatch_log_every == 0:
            log.error("camera %s: refusing frame %d (%d refused so far): %s; start the server "
                      "with the edge's --codec and --codec-weights", cam, frame.seq, n, e)

    def _expire(self) -> None:
        self._assembler.expire(time.perf_counter())
        for what, n in self._assembler.dropped.items():
            self.metrics.drop(what, n)
        self._assembler.dropped.clear()

    def _tell_dropped(self, obs_seq: int, reason: str) -> None:
        """Tell the robot that observation ``obs_seq`` will get no answer (once per seq), so
        it observes again at once instead of waiting out its timeout."""
        with self._notified_lock:
            if obs_seq in self._notified:
                return
            self._notified[obs_seq] = None
            while len(self._notified) > NOTIFIED_MEMORY:
                self._notified.popitem(last=False)
        self._actions_pub.put(wire.ObsDropped(robot=self.cfg.robot, obs_seq=obs_seq,
                                              reason=reason, server_id=self.server_id))
        self.metrics.count(f"told_dropped.{reason}")

    # ------------------------------------------------------------------ policy

    def _policy_loop(self, stop: threading.Event) -> None:
        while not stop.is_set():
            done = self._slot.get(timeout=0.1)
            if done is not None:
                self._serve(done)

    def _serve(self, done: Complete) -> None:
        t0 = time.perf_counter()
        obs, m = done.obs, self.metrics
        observation = Observation(
            images={c: done.images[c] for c in obs.cameras},
            state=np.array(obs.state, dtype=np.float32),  # a writable copy for torch
            instruction=obs.instruction, seq=obs.seq, task=obs.task,
            # The robot's committed actions (real-time chunking); a policy that cannot
            # condition on that many refuses them with a PolicyInputError, counted below.
            committed=np.array(obs.committed) if len(obs.committed) else None)
        try:
            chunk = self.policy.infer(observation)
            t1 = time.perf_counter()
            timings = {**done.timings, "assemble_ms": (done.completed - done.first_frame) * 1e3,
                       "queue_wait_ms": (t0 - done.completed) * 1e3, "policy_ms": (t1 - t0) * 1e3,
                       "server_ms": (t1 - done.first_frame) * 1e3}
            if obs.capture_ns:
                timings["capture_to_actions_ms"] = (time.time_ns() - obs.capture_ns) / 1e6
            msg = wire.Actions(robot=self.cfg.robot, obs_seq=obs.seq,
                               actions=np.asarray(chunk.actions, dtype=np.float32),
                               timings=timings, server_id=self.server_id,
                               max_committed=int(getattr(self.policy, "max_committed", 0)))
        except (PolicyError, wire.WireError) as e:  # bad input to, or NaN out of, the policy
            n = m.count(f"policy_errors.{type(e).__name__}")
            if n <= 10 or n % 1000 == 0:
                log.error("obs %d: no actions (%d so far): %s", obs.seq, n, e)
            self._tell_dropped(obs.seq, "policy_error")
            return
        except Exception as e:  # noqa: BLE001  the message boundary: logged, counted, dropped
            unexpected(m, "policy", f"robot {self.cfg.robot} obs {obs.seq}", e)
            self._tell_dropped(obs.seq, "policy_error")
            return
        self._actions_pub.put(msg)
        if self._recorder is not None:
            self._recorder.served(obs.seq, timings)
        for name in ("assemble_ms", "queue_wait_ms", "policy_ms", "server_ms",
                     "capture_to_actions_ms"):
            if name in timings:
                m.observe(name, timings[name])

    def _telemetry_loop(self, stop: threading.Event) -> None:
        while not stop.wait(self.cfg.telemetry_period_s):
            self._telemetry_pub.put(self.metrics.snapshot())


def main(cfg: ServerConfig, policy: Policy | None = None,
         stop: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set (or SIGINT/SIGTERM); 0 on a clean exit.

    ``policy`` replaces the one ``cfg`` names (tests, or a policy built in code).
    """
    stop = stop or threading.Event()
    try:
        cfg.validate()
        policy = policy if policy is not None else load_serving_policy(cfg)
        check_cameras(policy, cfg.cameras)
        decoders = open_decoders(cfg.codec, cfg.cameras, cfg.codec_options, cfg.codec_weights)
        recorder = ServerRecorder(cfg.rerun, cfg.robot) if cfg.rerun else None
    except (ConfigError, CodecError, PolicyError) as e:
        log.error("server: %s", e)
        return 2
    set_torch_threads(cfg.threads)
    metrics = Metrics(f"server:{cfg.robot}:{cfg.resolved_server_id()}")
    supervisor = Supervisor(stop)
    with handle_signals(stop):
        try:
            with session.open_session(cfg.zenoh) as zs:
                daemon = ServerDaemon(cfg, zs, decoders, policy, metrics, recorder)
                try:
                    daemon.start(supervisor)
                    while not stop.wait(0.2):  # a bounded wait: signals are handled promptly
                        pass
                finally:
                    supervisor.join()
                    daemon.close()
        except SessionError as e:
            log.error("server: %s", e)
            return 2
        finally:
            if recorder is not None:
                recorder.close()
    log.info("server stopped: %s", metrics.counters())
    return 1 if supervisor.failed else 0


def add_arguments(parser) -> None:
    add_dataclass_arguments(parser, ServerConfig)


def run(args) -> int:
    try:
        cfg = dataclass_from_args(ServerConfig, args)
    except ConfigError as e:
        log.error("server: %s", e)
        return 2
    return main(cfg)
