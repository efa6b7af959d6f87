"""`sparc sim`: the robot. Runs episodes of a task, asks the edge and server for actions.

    sparc sim --task lift --seeds 42 43 44 --connect tcp/127.0.0.1:7447 \\
        --run-mode realtime --results-json runs/sim.json

An observation (rendered only when one is needed) goes out as raw frames plus
an obs message (see :mod:`sim_client.link`); the chunk answering it feeds an
:class:`~sim_client.action_queue.ActionQueue` past the rows for the actions
executed since the observation (stalled steps do not count).

* **realtime**: the wall clock runs at ``control_freq``, one action per tick.
  A new observation is asked for when the queue falls to the threshold and
  none is in flight (or the one in flight is older than ``obs_timeout_s``); with
  ``max_in_flight`` N > 1, also while fewer than N are, every round trip / N executed
  actions (0: as many as the measured round trip needs).
  With ``hold_for_answer`` the robot runs lockstep's protocol on the wall clock:
  it executes the rows lockstep executes, then holds its pose until the answer to
  an observation taken there arrives.
  An empty queue is a stall: the arm holds its pose and the gripper keeps its
  last command (a zero gripper action would half-open it and drop the cube).
* **lockstep** (reproducible evaluation, what `sparc eval` does without a
  network): publish, wait for the answer (a timeout publishes again and is
  counted), execute the first ``chunk * (1 - threshold)`` actions, repeat.

In both modes a server's :class:`~sparc_stream.wire.ObsDropped` for the
observation in flight (the server gave up on it: a frame lost or undecodable, a
refresh pending, ...) ends the wait at once: the robot observes again, counts
``obs_dropped_by_server.<reason>`` and ``server_drops`` in the episode. A notice
for any other observation is ignored (``obs_dropped_ignored``).

Per episode: success, steps, stalls, timeouts and the latency from obs publish
to actions receive; with ``--results-json`` the episodes, one record per
answered observation and the telemetry go to a JSON file.
"""

from __future__ import annotations

import logging
import pathlib
import signal
import threading
import time
from collections.abc import Container
from dataclasses import dataclass

import numpy as np

from sim_client import results
from sim_client.action_queue import GRIPPER_OPEN, ActionQueue, hold, in_flight_for, may_send
from sim_client.latency import DelayEstimate, ExtraLatency
from sim_client.link import Answer, RobotLink, Sent, StartupTimeout
from sim_client.results import EpisodeResult
from sparc_stream import wire
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.daemon_config import SimConfig
from sparc_stream.session import SessionError, open_session
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)

EXIT_INTERRUPTED = 130
EXIT_NO_PEERS = 3


@dataclass
class _Pending:
    """A published observation waiting for its chunk."""

    step: int
    capture_start: float  # perf_counter before rendering
    capture_ms: float
    sent: Sent
    committed: int = 0  # committed actions sent with it
    executed: int = 0  # actions the robot had executed in the episode when it was taken


class SimClient:
    """Runs episodes on ``env`` through ``link``; ``stop`` ends the run between ticks."""

    def __init__(self, cfg: SimConfig, env, link: RobotLink, metrics: Metrics,
                 stop: threading.Event, recorder=None) -> None:
        self.cfg, self.env, self.link, self.metrics = cfg, env, link, metrics
        self.stop = stop
        self.recorder = recorder
        self.horizon = cfg.horizon or env.horizon
        self.instruction = cfg.instruction or env.instruction
        self.chunk_size: int | None = None  # learned from the first chunk
        self.results: list[EpisodeResult] = []
        self.records: list[dict] = []  # one per answered observation
        self.total_steps = 0
        self._pending: dict[int, _Pending] = {}
        self._gripper = GRIPPER_OPEN
        self._next_telemetry = time.monotonic()
        self.delay = DelayEstimate(cfg.control_freq)
        self.extra = ExtraLatency(cfg.extra_latency_ms, cfg.extra_jitter_ms)
        self.max_committed = 0  # what the server's policy conditions on (from its answers)

    def run(self) -> bool:
        """Every episode of the config; False if stopped before the end."""
        for index, seed in enumerate(self.cfg.episode_seeds()):
            if self.stop.is_set():
                return False
            result = self.run_episode(index, seed)
            self.results.append(result)
            log.info("episode %d (seed %d): %s in %d steps, %d stalls, %d timeouts, %.1f s",
                     index, seed, "success" if result.success else "failure", result.steps,
                     result.stalls, result.timeouts, result.wall_s)
        return not self.stop.is_set()

    def run_episode(self, index: int, seed: int) -> EpisodeResult:
        t0 = time.perf_counter()
        self.env.reset(seed)
        self._pending.clear()
        self._gripper = GRIPPER_OPEN
        for answer in self.link.answers():  # left over from the previous episode
            if isinstance(answer.msg, wire.Actions):
                self._stale(answer)
        ep = EpisodeResult(index, seed)
        if self.cfg.run_mode == "lockstep":
            self._lockstep(ep)
        else:
            self._realtime(ep)
        ep.wall_s = round(time.perf_counter() - t0, 3)
        ep.interrupted = self.stop.is_set() and not ep.success and ep.steps < self.horizon
        self.metrics.count("episodes")
        self.metrics.count("successes", int(ep.success))
        if self.recorder is not None:
            self.recorder.episode(self.total_steps, index, seed, ep.success)
        self._telemetry(force=True)
        return ep

    # ------------------------------------------------------------ the two modes

    def _realtime(self, ep: EpisodeResult) -> None:
        period = 1.0 / self.cfg.control_freq
        queue: ActionQueue | None = self._new_queue()
        in_flight: dict[int, _Pending] = {}  # obs seq -> awaiting its answer, oldest first
        next_tick = time.perf_counter()
        self.extra.clear()
        while not self.stop.is_set():
            for answer in self.extra.release(self.link.answers()):
                if isinstance(answer.msg, wire.ObsDropped):
                    if self._dropped(answer.msg, in_flight, ep):
                        del in_flight[answer.msg.obs_seq]  # re-observe now, not after a timeout
                    continue
                got = self._accept(answer, ep)
                if got is None:
                    continue
                pending, msg = got
                if queue is None:  # the first chunk ever tells the chunk size
                    queue = self._new_queue(len(msg.actions))
                    queue.next_step = ep.steps
                before = queue.dropped
                self.records[-1]["kept"] = queue.add_answer(  # the record _accept just made
                    self._rows(msg.actions), _executed(ep) - pending.executed)
                ep.dropped_actions += queue.dropped - before
                self.metrics.drop("actions", queue.dropped - before)
                if queue.unlooked > ep.unlooked:
                    self.metrics.count("unlooked_answers", queue.unlooked - ep.unlooked)
                    ep.unlooked = queue.unlooked
                for seq in [s for s in in_flight if s <= msg.obs_seq]:  # answered, or passed
                    del in_flight[seq]
            if self.cfg.hold_for_answer:
                ask = queue is None or len(queue) == 0
            else:
                ask_at = self.delay.steps + self.cfg.delay_margin_steps
                ask = queue is None or queue.needs_observation(ask_at)
            if ask:
                self._expire_in_flight(in_flight, ep)
                if self._may_observe(in_flight, ep, queue is not None and queue.looking):
                    pending = self._observe(ep, self._committed(queue))
                    in_flight[pending.sent.seq] = pending
            action = queue.pop() if queue is not None else None
            if queue is not None and queue.looks > ep.looks:
                self.metrics.count("looks_before_grip", queue.looks - ep.looks)
                ep.looks = queue.looks
            if self._execute(action, ep, len(queue) if queue is not None else 0):
                return
            self._telemetry()
            next_tick += period
            delay = next_tick - time.perf_counter()
            if delay > 0:
                self.stop.wait(delay)
            elif -delay > period:  # too far behind to catch up: drop the missed ticks
                ep.overruns += 1
                self.metrics.count("overruns")
                next_tick = time.perf_counter()

    def _rows(self, actions: np.ndarray) -> np.ndarray:
        """The rows of a chunk the real-time robot queues: with ``hold_for_answer`` those
        lockstep executes, else all."""
        return self._lockstep_rows(actions) if self.cfg.hold_for_answer else actions

    def _lockstep_rows(self, actions: np.ndarray) -> np.ndarray:
        """The first chunk * (1 - threshold) rows: what lockstep executes of a chunk."""
        return actions[:max(1, int(len(actions) * (1.0 - self.cfg.chunk_size_threshold)))]

    def _expire_in_flight(self, in_flight: dict[int, _Pending], ep: EpisodeResult) -> None:
        now = time.perf_counter()
        for seq in [s for s, p in in_flight.items()
                    if now - p.sent.published > self.cfg.obs_timeout_s]:
            ep.timeouts += 1
            self.metrics.count("obs_timeouts")
            del in_flight[seq]

    def _may_observe(self, in_flight: dict[int, _Pending], ep: EpisodeResult,
                     looking: bool) -> bool:
        """:func:`~sim_client.action_queue.may_send` for the observations in flight."""
        since = _executed(ep) - next(reversed(in_flight.values())).executed if in_flight else 0
        return may_send(len(in_flight), since, self.delay.steps, self.max_in_flight(), looking)

    def max_in_flight(self) -> int:
        """``max_in_flight``, or with 0 what the measured round trip needs (one before the
        first chunk tells the chunk size, and while holding for each answer)."""
        if self.cfg.max_in_flight:
            return self.cfg.max_in_flight
        if self.cfg.hold_for_answer or self.chunk_size is None:
            return 1
        return in_flight_for(self.delay.steps, self.chunk_size)

    def _lockstep(self, ep: EpisodeResult) -> None:
        while not self.stop.is_set():
            pending = self._observe(ep)
            msg = self._await(pending, ep)
            if isinstance(msg, wire.ObsDropped):
                continue  # the server gave up on it: observe again at once
            if msg is None:
                if self.stop.is_set():
                    return
                ep.timeouts += 1
                self.metrics.count("lockstep_timeouts")
                log.warning("no actions for obs %d within %.1f s: publishing again",
                            pending.sent.seq, self.cfg.lockstep_timeout_s)
                continue
            for action in self._lockstep_rows(msg.actions):
                if self._execute(action, ep, 0):
                    return

    def _await(self, pending: _Pending,
               ep: EpisodeResult) -> wire.Actions | wire.ObsDropped | None:
        """The answer to ``pending``, the server's drop notice for it, or None (timeout)."""
        deadline = time.perf_counter() + self.cfg.lockstep_timeout_s
        while not self.stop.is_set():
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            answer = self.link.wait_answer(min(left, 0.1))
            self._telemetry()
            if answer is None:
                continue
            if isinstance(answer.msg, wire.ObsDropped):
                if self._dropped(answer.msg, {pending.sent.seq}, ep):
                    return answer.msg
                continue
            got = self._accept(answer, ep)
            if got is not None and got[1].obs_seq == pending.sent.seq:
                return got[1]
        return None

    # ------------------------------------------------------------ steps

    def _new_queue(self, chunk_size: int | None = None) -> ActionQueue | None:
        self.chunk_size = self.chunk_size or chunk_size
        if self.chunk_size is None:
            return None
        return ActionQueue(self.chunk_size, self.cfg.chunk_size_threshold, self.cfg.aggregation,
                           reanchor=self.cfg.reanchor,
                           look_before_grip=self.cfg.look_before_grip)

    def _committed(self, queue: ActionQueue | None) -> np.ndarray | None:
        """The queued actions the robot executes before an answer can arrive, as many as
        the measured round trip plus a margin, up to what the server's policy takes."""
        if queue is None or self.cfg.committed == "off" or self.max_committed == 0:
            return None
        n = min(self.delay.steps + self.cfg.delay_margin_steps, self.max_committed)
        prefix = queue.peek(n)
        return prefix if len(prefix) else None

    def _observe(self, ep: EpisodeResult, committed: np.ndarray | None = None) -> _Pending:
        start = time.perf_counter()
        capture_ns = time.time_ns()
        images = {c: self.env.render_camera(c) for c in self.cfg.cameras}
        state = self.env.observe(with_images=False).state
        capture_ms = (time.perf_counter() - start) * 1e3
        sent = self.link.publish(images, state, self.env.task, self.instruction, capture_ns,
                                 committed)
        pending = _Pending(ep.steps, start, capture_ms, sent,
                           0 if committed is None else len(committed), _executed(ep))
        self._pending[sent.seq] = pending
        ep.observations += 1
        self.metrics.count("observations")
        self.metrics.observe("capture_ms", capture_ms)
        self.metrics.observe("publish_ms", sent.publish_ms)
        if self.recorder is not None:
            self.recorder.frames(sent.seq, self.total_steps, images)
        return pending

    def _accept(self, answer: Answer,
                ep: EpisodeResult) -> tuple[_Pending, wire.Actions] | None:
        """Match a chunk to the observation it answers; None (counted) if it answers none."""
        msg = answer.msg
        pending = self._pending.pop(msg.obs_seq, None)
        if pending is None:
            ep.stale_answers += 1
            self._stale(answer)
            return None
        roundtrip = (answer.received - pending.sent.published) * 1e3
        e2e = (answer.received - pending.capture_start) * 1e3
        ep.chunks += 1
        ep.roundtrip_ms.append(roundtrip)
        self.delay.add(roundtrip)
        self.max_committed = msg.max_committed
        self.metrics.count("chunks")
        self.metrics.observe("roundtrip_ms", roundtrip)
        self.metrics.observe("e2e_ms", e2e)
        self.records.append({
            "episode": ep.index, "seq": msg.obs_seq, "step": pending.step,
            "capture_ms": pending.capture_ms, "publish_ms": pending.sent.publish_ms,
            "roundtrip_ms": roundtrip, "e2e_ms": e2e, "raw_bytes": pending.sent.raw_bytes,
            "obs_bytes": pending.sent.obs_bytes,
            "late_steps": ep.steps - pending.step,
            "executed_since": _executed(ep) - pending.executed, "chunk": len(msg.actions),
            "committed": pending.committed,
            "server_id": msg.server_id, "server": dict(msg.timings)})
        if self.recorder is not None:
            self.recorder.answer(msg.obs_seq, self.total_steps, roundtrip, e2e, msg.actions)
        return pending, msg

    def _dropped(self, msg: wire.ObsDropped, in_flight: Container[int],
                 ep: EpisodeResult) -> bool:
        """A server's drop notice: True (counted) if it names an observation in flight
        (``in_flight``: their seqs)."""
        if msg.obs_seq not in in_flight:
            self.metrics.count("obs_dropped_ignored")
            return False
        self._pending.pop(msg.obs_seq, None)
        ep.server_drops += 1
        self.metrics.count(f"obs_dropped_by_server.{msg.reason}")
        log.debug("server %s dropped obs %d (%s): observing again", msg.server_id, msg.obs_seq,
                  msg.reason)
        return True

    def _stale(self, answer: Answer) -> None:
        n = self.metrics.count("actions_stale")
        if n <= 10:
            log.info("chunk for obs %d answers no observation of this episode: ignored",
                     answer.msg.obs_seq)

    def _execute(self, action: np.ndarray | None, ep: EpisodeResult, queue_len: int) -> bool:
        """One control step; True when the episode is over (success or horizon)."""
        stalled = action is None
        if stalled:
            ep.stalls += 1
            ep.stalls_before_first_chunk += int(ep.chunks == 0)
            self.metrics.stall()
            action = hold(self._gripper)
        self._gripper = float(action[-1])
        with self.metrics.timer("step_ms"):
            self.env.step(action)
        ep.steps += 1
        self.total_steps += 1
        if self.recorder is not None:
            self.recorder.action(self.total_steps, action, stalled, queue_len)
        if self.env.success():
            ep.success = True
            return True
        return ep.steps >= self.horizon

    def _telemetry(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now >= self._next_telemetry:
            self.link.publish_telemetry()
            self._next_telemetry = now + self.cfg.telemetry_period_s


def _executed(ep: EpisodeResult) -> int:
    """Actions executed in the episode so far: a stall holds the pose and executes none."""
    return ep.steps - ep.stalls


# ------------------------------------------------------------------ entry points


def _check_env_config(cfg: SimConfig, tasks: dict) -> None:
    if cfg.task not in tasks:
        raise ConfigError(f"task={cfg.task!r} is not one of {sorted(tasks)}")
    if cfg.image_height != cfg.image_width:
        raise ConfigError(f"the sim renders square frames: image_height={cfg.image_height} "
                          f"!= image_width={cfg.image_width}")


def main(cfg: SimConfig, stop: threading.Event | None = None, env=None,
         ready: threading.Event | None = None) -> int:
    """Run the episodes of ``cfg``; 0 when all ran, 130 when stopped, 3 when no peers came.

    ``ready`` is set once the env and the Zenoh session are up (from then on ``stop``
    ends the run cleanly; before, building the env cannot be interrupted by an event).
    """
    cfg.validate()
    stop = stop or threading.Event()
    from sim_client.envs import CAMERAS, TASKS, make_env  # MuJoCo: only when the sim runs

    _check_env_config(cfg, TASKS)
    unknown = [c for c in cfg.cameras if c not in CAMERAS]
    if unknown:
        raise ConfigError(f"cameras {unknown} are not sim cameras {list(CAMERAS)}")
    own_env = env is None
    seeds = cfg.episode_seeds()
    env = env if env is not None else make_env(cfg.task, image_size=cfg.image_height,
                                               seed=seeds[0])
    metrics = Metrics(f"sim:{cfg.robot}")
    recorder = None
    client: SimClient | None = None
    t0 = time.perf_counter()
    complete = False
    try:
        if cfg.rerun:
            from sim_client.recording import SimRecorder

            recorder = SimRecorder(cfg.rerun, cfg.robot)
        with open_session(cfg.zenoh) as zs:
            link = RobotLink(zs, cfg.robot, cfg.cameras, cfg.image_height * cfg.image_width * 3,
                             metrics, use_shm=cfg.zenoh.shared_memory,
                             inbox_bytes=cfg.actions_inbox_bytes)
            if ready is not None:
                ready.set()
            try:
                if not link.wait_for_roles(cfg.wait_for, cfg.startup_timeout_s, stop):
                    return EXIT_INTERRUPTED
                client = SimClient(cfg, env, link, metrics, stop, recorder)
                complete = client.run()
            except StartupTimeout as e:
                log.error("%s", e)
                return EXIT_NO_PEERS
            finally:
                link.publish_telemetry()
                link.close()
    finally:
        if recorder is not None:
            recorder.close()
        if own_env:
            env.close()
        if client is not None:
            report = results.report(cfg, client, metrics, complete,
                                    time.perf_counter() - t0)
            print(results.format_table(report))
            if cfg.results_json:
                results.write_json(pathlib.Path(cfg.results_json), report)
    return 0 if complete else EXIT_INTERRUPTED


def add_arguments(parser) -> None:
    add_dataclass_arguments(parser, SimConfig)


def install_stop_handlers(stop: threading.Event, ready: threading.Event) -> dict:
    """SIGINT/SIGTERM set ``stop`` once ``ready``; before that (building the env, seconds)
    they interrupt at once. A second signal gets the default (immediate) behaviour."""
    previous = {}

    def handler(signum, frame):
        for sig, old in previous.items():
            signal.signal(sig, old)
        if not ready.is_set():
            raise KeyboardInterrupt(signal.Signals(signum).name)
        log.info("%s: stopping after this control step", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def run(args) -> int:
    try:
        cfg = dataclass_from_args(SimConfig, args)
    except ConfigError as e:
        log.error("%s", e)
        return 2
    stop, ready = threading.Event(), threading.Event()
    previous = install_stop_handlers(stop, ready)
    try:
        return main(cfg, stop, ready=ready)
    except (ConfigError, SessionError) as e:
        log.error("%s", e)
        return 2
    except KeyboardInterrupt as e:
        log.info("%s before the first episode: stopped", e)
        return EXIT_INTERRUPTED
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
