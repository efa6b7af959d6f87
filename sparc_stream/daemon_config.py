"""Typed configs of the three daemons: ``sparc edge``, ``sparc server``, ``sparc sim``.

Each is a dataclass whose fields carry their help text, so ``sparc edge --help``
documents every option; a YAML/TOML file given with ``--config`` fills them and
flags override the file (see :mod:`sparc_stream.config`). The Zenoh options
are nested under ``zenoh`` in a file and are plain flags (``--mode``,
``--connect``, ...) on the command line. ``validate()`` names the bad value.

    add_dataclass_arguments(parser, EdgeConfig)
    cfg = dataclass_from_args(EdgeConfig, args)
"""

from __future__ import annotations

import math
import os
import socket
from dataclasses import dataclass, field
from typing import Any

from sparc_stream import deploy, keys, wire
from sparc_stream.config import ConfigError
from sparc_stream.session import ZenohConfig
from sparc_stream.types import CAMERAS

AGGREGATIONS = ("weighted_average", "latest_only", "average", "conservative")
RUN_MODES = ("realtime", "lockstep")
SOURCES = ("zenoh", "opencv")
STATE_SOURCES = ("zenoh", "none")
MAX_SIDE = 4096


def _opt(default: Any, help_: str, **meta: Any) -> Any:
    if isinstance(default, dict):
        return field(default_factory=lambda: dict(default), metadata={"help": help_, **meta})
    return field(default=default, metadata={"help": help_, **meta})


def _robot() -> Any:
    return _opt("robot0", "robot name, the <robot> chunk of every key expression")


def _cameras() -> Any:
    return _opt(CAMERAS, "camera names, in the order the policy takes them")


def _batch_cameras() -> Any:
    # Measured with `sparc demo` on the 2-core CPU machine (results/batching): batched, the
    # encode and decode stages cost the same, and end to end it was 38 ms slower (p50 225
    # against 187 ms, one run right after the other), since a batch waits for every camera
    # where one camera at a time lets the server decode the first while the edge encodes
    # the next.
    return _opt(False, "run a learned codec's transforms once per observation over all its "
                "cameras instead of once per camera (bytes unchanged; on a CPU host it only "
                "delays the first camera)")


def _zenoh() -> Any:
    return field(default_factory=ZenohConfig, metadata={"help": "Zenoh session options"})


def _telemetry() -> Any:
    return _opt(1.0, "seconds between telemetry messages on sparc/<robot>/telemetry")


def _size(what: str) -> Any:
    return _opt(128, f"image {what} in pixels of every camera stream")


def _check_common(cfg: Any, role: str) -> None:
    try:
        keys.check_name(cfg.robot, "robot")
        for cam in cfg.cameras:
            keys.check_name(cam, "camera")
    except keys.InvalidName as e:
        raise ConfigError(str(e)) from e
    if not cfg.cameras:
        raise ConfigError("cameras: at least one camera is needed")
    dupes = sorted({c for c in cfg.cameras if cfg.cameras.count(c) > 1})
    if dupes:
        raise ConfigError(f"cameras: {dupes} listed more than once")
    _positive("telemetry_period_s", cfg.telemetry_period_s)
    cfg.zenoh.validate()
    if cfg.zenoh.tls_dir is not None:  # --tls-dir: this daemon's own credentials
        deploy.check_daemon_identity(cfg.zenoh.tls_dir, role, cfg.robot)


def _check_size(cfg: Any) -> None:
    for name in ("image_height", "image_width"):
        v = getattr(cfg, name)
        if not 0 < v <= MAX_SIDE:
            raise ConfigError(f"{name}={v} is not in 1..{MAX_SIDE}")


def _positive(name: str, v: float) -> None:
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"{name}={v!r} must be a positive number")


def _choice(name: str, v: str, choices: tuple[str, ...]) -> None:
    if v not in choices:
        raise ConfigError(f"{name}={v!r} is not one of {choices}")


def _check_codec(cfg: Any) -> None:
    if not cfg.codec or not cfg.codec.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"codec={cfg.codec!r} is not a codec name (letters, digits, _ and -)")
    if cfg.threads < 1:
        raise ConfigError(f"threads={cfg.threads} must be at least 1")


@dataclass
class EdgeConfig:
    robot: str = _robot()
    cameras: tuple[str, ...] = _cameras()
    source: str = _opt("zenoh", "where frames come from: zenoh (the sim's raw topic, shared "
                       "memory on one host) or opencv (VideoCapture devices)", choices=SOURCES)
    opencv_sources: tuple[str, ...] = _opt((), "with --source opencv, one per camera: a device "
                                           "index (0), a video file or a stream URL")
    opencv_loop: bool = _opt(True, "with --source opencv, replay a video file from its start "
                             "when it ends")
    state_source: str = _opt("zenoh", "where observations (robot state, instruction) come from: "
                             "zenoh (Obs messages on sparc/<robot>/obs) or none (with --source "
                             "opencv only: the edge publishes its own Obs with a zero state at "
                             "--capture-fps)", choices=STATE_SOURCES)
    capture_fps: float = _opt(10.0, "with --state-source none, observations per second the edge "
                              "captures and publishes")
    task: str = _opt("", "with --state-source none, the task named in the edge's own Obs")
    instruction: str = _opt("", "with --state-source none, the language instruction of the "
                            "edge's own Obs")
    max_pending_s: float = _opt(2.0, "drop a raw frame or an observation that finds no partner "
                                "(same seq) within this many seconds")
    max_frame_age_s: float = _opt(1.0, "refuse a camera frame captured longer ago than this; "
                                  "an opencv camera that gives no newer frame within it is "
                                  "reported stalled and restarted")
    image_height: int = _size("height")
    image_width: int = _size("width")
    codec: str = _opt("hyperprior", "codec of every camera stream (a name from codec.registry: "
                      "hyperprior, sparc, jpeg, webp, h264, ...)")
    codec_options: dict[str, Any] = _opt({}, "codec options as KEY=VALUE, e.g. quality=80 crf=38")
    codec_weights: str = _opt("", "weights file of a learned codec (empty: the shipped model)")
    # No device option: a learned codec's hyper-synthesis and mask run on the CPU on both
    # ends, so their entropy parameters match bit for bit (docs/ARCHITECTURE.md, determinism).
    threads: int = _opt(1, "torch CPU threads of a learned codec")
    batch_cameras: bool = _batch_cameras()
    telemetry_period_s: float = _telemetry()
    zenoh: ZenohConfig = _zenoh()

    def validate(self) -> None:
        _check_common(self, "edge")
        _check_size(self)
        _check_codec(self)
        _choice("source", self.source, SOURCES)
        _choice("state_source", self.state_source, STATE_SOURCES)
        if self.source == "opencv" and len(self.opencv_sources) != len(self.cameras):
            raise ConfigError(f"source=opencv needs one opencv_sources entry per camera: "
                              f"{len(self.opencv_sources)} for cameras {list(self.cameras)}")
        if self.source == "zenoh" and self.state_source != "zenoh":
            raise ConfigError(f"state_source={self.state_source!r} needs source=opencv: raw "
                              "frames from zenoh come with the robot's own Obs")
        _positive("capture_fps", self.capture_fps)
        _positive("max_pending_s", self.max_pending_s)
        _positive("max_frame_age_s", self.max_frame_age_s)


@dataclass
class ServerConfig:
    robot: str = _robot()
    cameras: tuple[str, ...] = _cameras()
    codec: str = _opt("hyperprior", "codec the edge uses; frames of another codec, model or "
                      "weights are refused with the reason logged")
    codec_options: dict[str, Any] = _opt({}, "decoder options as KEY=VALUE")
    codec_weights: str = _opt("", "weights file of a learned codec (empty: the shipped model)")
    policy: str = _opt("default", "policy to serve: default (the shipped flow-matching chunk "
                       "policy) or openpi:HOST:PORT (a remote openpi websocket policy server; "
                       "policy options key_map=FILE.yaml, timeout_s)")
    policy_path: str = _opt("", "policy checkpoint (safetensors + manifest); empty: shipped")
    policy_options: dict[str, Any] = _opt({}, "policy options as KEY=VALUE")
    device: str = _opt("cpu", "torch device of the policy (cpu, cuda, cuda:1); learned decoders "
                       "stay on the CPU, as the edge's encoders do, for bit-exact entropy "
                       "parameters")
    threads: int = _opt(1, "torch CPU threads")
    batch_cameras: bool = _batch_cameras()
    server_id: str = _opt("", "id sent with every action chunk (empty: <hostname>-<pid>)")
    max_obs_age_s: float = _opt(2.0, "drop an observation whose frames have not all arrived "
                                "within this many seconds")
    frames_overdue_s: float = _opt(0.25, "give up sooner on an observation whose frames have "
                                   "not all arrived this many seconds after it, or three times "
                                   "the slowest of the last 32 completions if longer (a frame "
                                   "lost on the way), and tell the robot")
    refresh_interval_s: float = _opt(0.25, "while a camera stream is broken (gap, desync, "
                                     "corrupt frame), ask the edge for a refresh at most this "
                                     "often")
    max_frame_age_s: float = _opt(1.0, "refuse an observation a camera frame of which was "
                                  "captured more than this many seconds before it (both "
                                  "times are the robot host's clock)")
    max_image_side: int = _opt(2048, "refuse frames and observations taller or wider than this "
                               "many pixels, before anything is decoded")
    max_payload_bytes: int = _opt(4 * 2**20, "refuse frames whose codec payload is larger than "
                                  "this many bytes, before anything is decoded")
    inbox_bytes: int = _opt(64 * 2**20, "bytes of frames and observations waiting for the "
                            "decode thread at most; beyond it new ones are dropped "
                            "(dropped.inbox.<topic>)")
    mismatch_log_every: int = _opt(100, "log one in this many refused frames of another codec, "
                                   "model or weights (all are counted)")
    rerun: str = _opt("", "record decoded frames, masks, bit allocation and latency to this "
                      ".rrd file (empty: off)")
    telemetry_period_s: float = _telemetry()
    zenoh: ZenohConfig = _zenoh()

    def validate(self) -> None:
        _check_common(self, "server")
        _check_codec(self)
        _positive("max_obs_age_s", self.max_obs_age_s)
        _positive("frames_overdue_s", self.frames_overdue_s)
        _positive("refresh_interval_s", self.refresh_interval_s)
        _positive("max_frame_age_s", self.max_frame_age_s)
        if not 0 < self.max_image_side <= wire.MAX_IMAGE_SIDE:
            raise ConfigError(f"max_image_side={self.max_image_side} is not in "
                              f"1..{wire.MAX_IMAGE_SIDE}")
        if not 0 < self.max_payload_bytes <= wire.MAX_ARRAY_BYTES:
            raise ConfigError(f"max_payload_bytes={self.max_payload_bytes} is not in "
                              f"1..{wire.MAX_ARRAY_BYTES}")
        if self.inbox_bytes < self.max_payload_bytes:
            raise ConfigError(f"inbox_bytes={self.inbox_bytes} must hold at least one frame "
                              f"(max_payload_bytes={self.max_payload_bytes})")
        if self.mismatch_log_every < 1:
            raise ConfigError(f"mismatch_log_every={self.mismatch_log_every} must be at least 1")
        if self.rerun and not self.rerun.endswith(".rrd"):
            raise ConfigError(f"rerun={self.rerun!r} must name a .rrd file")

    def resolved_server_id(self) -> str:
        return self.server_id or f"{socket.gethostname()}-{os.getpid()}"


@dataclass
class SimConfig:
    robot: str = _robot()
    task: str = _opt("lift", "task of sim_client.envs.TASKS (lift, stack, pickplacecan)")
    instruction: str = _opt("", "language instruction sent with every observation "
                            "(empty: the task's default)")
    cameras: tuple[str, ...] = _cameras()
    image_height: int = _size("height")
    image_width: int = _size("width")
    control_freq: float = _opt(20.0, "real-time mode: control steps per second of wall clock "
                               "(the env's own controller runs at 20 Hz)")
    episodes: int = _opt(3, "episodes to run (ignored when --seeds is given)")
    seeds: tuple[int, ...] = _opt((), "one episode per seed (empty: seeds 0..episodes-1)")
    horizon: int = _opt(0, "control steps before an episode counts as failed (0: the task's "
                        "horizon, as `sparc eval` uses)")
    chunk_size_threshold: float = _opt(0.5, "ask for the next chunk when the action queue "
                                       "falls to this fraction of a chunk (0..1); lockstep "
                                       "executes chunk * (1 - threshold) actions per chunk")
    # latest_only, not LeRobot's weighted_average: with the answer ~3.4 control steps late
    # (CPU server), blending the stale plan into the fresh one cost Lift episodes (sparc
    # demo, seeds 42-61, 20 Hz, before the queue's placement fix: latest_only 17/20 and
    # 13/20 in two runs, weighted_average 12/20; an offline replay at a fixed 4-step delay:
    # 7/8 vs 4/8). After the fix latest_only keeps 18/20 (results/demo_realtime_aligned.json);
    # weighted_average has not been measured again.
    aggregation: str = _opt("latest_only", "how overlapping chunks merge: "
                            + ", ".join(AGGREGATIONS), choices=AGGREGATIONS)
    run_mode: str = _opt("realtime", "realtime: wall clock at the control rate, an empty queue "
                         "is a stall; lockstep: the sim waits for the server (reproducible "
                         "evaluation)", choices=RUN_MODES)
    lockstep_timeout_s: float = _opt(10.0, "in lockstep, seconds to wait for actions before "
                                     "counting a timeout and publishing the observation again")
    obs_timeout_s: float = _opt(2.0, "in real time, seconds after which an unanswered "
                                "observation no longer blocks asking for a new one")
    committed: str = _opt("auto", "real time: send the server the queued actions the robot "
                          "executes before the answer can arrive (round trip estimated from "
                          "the last answers, plus --delay-margin-steps), up to what the "
                          "server's policy conditions on (auto), or never (off)",
                          choices=("auto", "off"))
    reanchor: bool = _opt(True, "real time: shift the rest of each arriving chunk by the pose "
                          "its first rows would have moved and the actions executed since "
                          "its observation did not, so the correction the policy planned "
                          "first is still made (sim_client.action_queue.reanchor)")
    # The step-clock replay (`sparc eval --queue`, shipped policy, raw frames, 30 seeds from
    # 42, results/queue): Stack 21 -> 24/30 at a 4-step delay, 17 -> 20 at 8, 14 -> 17 at 12;
    # PickPlaceCan 27 -> 29 at 8, 20 -> 28 at 12. At no delay every chunk is fresh: no look.
    look_before_grip: bool = _opt(True, "real time: before a gripper change planned from an "
                                  "observation older than the pose it would happen at, stop, "
                                  "observe and make the change from the answer to that still "
                                  "pose, as lockstep does (sim_client.action_queue)")
    delay_margin_steps: int = _opt(1, "real time: control steps added to the measured round "
                                   "trip, for the committed prefix and for when to ask")
    hold_for_answer: bool = _opt(False, "real time: execute chunk * (1 - threshold) actions "
                                 "of each chunk, then hold the pose until the answer to an "
                                 "observation taken there arrives (lockstep's protocol on the "
                                 "wall clock: a late answer costs time, not precision)")
    # Measured with the shipped policy (results/realtime): before the observations in
    # flight were spaced by executed actions, Lift 30/30 at 400 ms extra with one in flight
    # and 3/30 with three, PickPlaceCan 15/30 at 200 ms extra with two (22/30 with one).
    # Spaced, as many as the round trip needs (0, the default) keep Stack 13/30 and
    # PickPlaceCan 17/30 at 400 ms extra against 9/30 and 10/30 with one; up to half a
    # chunk of round trip that is one, as before.
    max_in_flight: int = _opt(0, "real time: observations awaiting their answer at once; "
                              "above 1 the robot asks again every round trip / N executed "
                              "actions, so a slow link does not run the queue dry; 0: as "
                              "many as the measured round trip needs, one up to half a "
                              "chunk (sim_client.action_queue.in_flight_for)")
    extra_latency_ms: float = _opt(0.0, "real time: hold every received chunk back this long "
                                   "(emulates a slow uplink on one machine)")
    extra_jitter_ms: float = _opt(0.0, "real time: plus a uniform random delay up to this")
    actions_inbox_bytes: int = _opt(4 * 2**20, "bytes of action chunks waiting for the control "
                                    "loop at most; beyond it the oldest are dropped "
                                    "(dropped.inbox.actions)")
    wait_for: tuple[str, ...] = _opt(("edge", "server"), "liveliness roles "
                                     "(sparc/<robot>/alive/<role>) that must be up before the "
                                     "first episode (empty: start at once)")
    startup_timeout_s: float = _opt(180.0, "seconds to wait for the --wait-for roles before "
                                    "giving up")
    results_json: str = _opt("", "write per-episode results (success, steps, stalls, "
                             "latency) and telemetry to this JSON file (empty: off)")
    rerun: str = _opt("", "record camera frames, actions and latency to this .rrd file "
                      "(empty: off)")
    telemetry_period_s: float = _telemetry()
    zenoh: ZenohConfig = _zenoh()

    def validate(self) -> None:
        _check_common(self, "robot")
        _check_size(self)
        if not self.task.isidentifier():
            raise ConfigError(f"task={self.task!r} is not a task name")
        _positive("control_freq", self.control_freq)
        if self.episodes < 1:
            raise ConfigError(f"episodes={self.episodes} must be at least 1")
        if any(s < 0 for s in self.seeds):
            raise ConfigError(f"seeds={list(self.seeds)} must be non-negative")
        if self.delay_margin_steps < 0 or self.extra_latency_ms < 0 or self.extra_jitter_ms < 0:
            raise ConfigError("delay_margin_steps, extra_latency_ms and extra_jitter_ms must "
                              "be >= 0")
        if self.horizon < 0:
            raise ConfigError(f"horizon={self.horizon} must be 0 (the task's) or positive")
        if self.max_in_flight < 0:
            raise ConfigError(f"max_in_flight={self.max_in_flight} must be 0 (auto) or more")
        if self.hold_for_answer and self.max_in_flight > 1:
            raise ConfigError("hold_for_answer waits for one answer at a time: leave "
                              "max_in_flight at 1 (or 0)")
        if not 0.0 <= self.chunk_size_threshold <= 1.0:
            raise ConfigError(f"chunk_size_threshold={self.chunk_size_threshold} is not in 0..1")
        _choice("aggregation", self.aggregation, AGGREGATIONS)
        _choice("run_mode", self.run_mode, RUN_MODES)
        _positive("lockstep_timeout_s", self.lockstep_timeout_s)
        _positive("obs_timeout_s", self.obs_timeout_s)
        _positive("startup_timeout_s", self.startup_timeout_s)
        if self.actions_inbox_bytes < wire.MAX_CHUNK * 64:
            raise ConfigError(f"actions_inbox_bytes={self.actions_inbox_bytes} is under "
                              f"{wire.MAX_CHUNK * 64}, too small for one chunk")
        try:
            for role in self.wait_for:
                keys.check_name(role, "wait_for role")
        except keys.InvalidName as e:
            raise ConfigError(str(e)) from e
        if self.rerun and not self.rerun.endswith(".rrd"):
            raise ConfigError(f"rerun={self.rerun!r} must name a .rrd file")

    def episode_seeds(self) -> tuple[int, ...]:
        return self.seeds or tuple(range(self.episodes))
