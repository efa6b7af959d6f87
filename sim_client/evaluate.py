"""`sparc eval`: closed-loop task success of a policy, lockstep (no network).

    sparc eval --policy server/zoo/default_policy.safetensors --task all --episodes 50 \\
        --seed 42 --json runs/eval.json [--codec jpeg --codec-option quality=50]

Episode i of every task starts from seed ``seed + i`` (training demos use seeds
>= 1000, so the default 42.. are held out). Each round: observe (render the
cameras) -> optionally pass every frame through a codec stream per camera ->
infer a chunk -> execute its first ``--execute`` actions (receding horizon),
stopping at the first successful step or at the task's horizon. Success rates
come with Wilson 95 % intervals; with a codec the mean bpp of the frames the
policy saw (latent bytes, as `sparc demo` counts them) and their mean payload
bytes are reported beside them.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import pathlib
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from server import DEFAULT_POLICY  # torch-free: the path only
from sim_client.action_queue import (
    GRIPPER_OPEN,
    ActionQueue,
    hold,
    in_flight_for,
    may_send,
    stretch,
)
from sim_client.action_queue import reanchor as reanchor_chunk
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import SimConfig
from sparc_stream.procs import sigterm_interrupts
from sparc_stream.types import Observation

log = logging.getLogger(__name__)



class EvalError(ConfigError):
    """An evaluation option is wrong (unknown task, bad codec option...): the CLI prints
    it as one error line and exits 2, like any other bad option."""


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise EvalError(f"successes {successes} out of range for n={n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def parse_codec_options(items: list[str]) -> dict[str, Any]:
    """``["quality=50", "crf=38"]`` -> ``{"quality": 50, "crf": 38}`` (YAML scalars)."""
    from codec.streams import CodecOptionError, parse_options

    try:
        return parse_options(items)
    except CodecOptionError as e:
        raise EvalError(f"--codec-option: {e}") from e


class CodecStreams:
    """One encoder/decoder pair per camera, opened as the edge and the server open theirs."""

    def __init__(self, name: str, options: dict[str, Any], cameras: tuple[str, ...]):
        """``options`` may hold ``weights``: a learned codec's zoo name or .safetensors."""
        from codec.api import CodecError
        from codec.streams import open_decoders, open_encoders, split_options

        rest = {k: v for k, v in options.items() if k != "weights"}
        weights = str(options.get("weights", ""))
        try:
            enc_options, dec_options = split_options(name, rest)
            self.encoders = open_encoders(name, cameras, enc_options, weights)
            self.decoders = open_decoders(name, cameras, dec_options, weights)
        except CodecError as e:
            raise EvalError(str(e)) from e
        self.name, self.options = name, options
        self.reset_counters()

    def identity(self) -> dict[str, Any]:
        """What the report records of the codec: name, options and, for a learned one, the
        model and weights its streams loaded (a zoo name may later point at others)."""
        first = next(iter(self.encoders.values()))
        return {"name": self.name, "options": self.options, "model": first.model_id,
                "weights_hash": first.weights_hash}

    def reset_counters(self) -> None:
        """Start counting anew (per task): per frame, all cameras, the bpp of y + z alone
        (the paper's figure, as `sparc demo` reports it) and the whole payload's bytes."""
        self.bits: list[float] = []
        self.payload_bytes: list[int] = []

    def reset(self) -> None:
        """A new episode is a new stream: the first frame decodes on its own."""
        for enc in self.encoders.values():
            enc.request_refresh()
        for dec in self.decoders.values():
            dec.reset()

    def code(self, camera: str, image: np.ndarray, state: np.ndarray | None) -> tuple[
            np.ndarray, float]:
        """One camera's frame through its stream, counted: the decoded image and its bpp."""
        frame = self.encoders[camera].encode(image, state)
        decoded = self.decoders[camera].decode(frame, state)
        h, w = image.shape[:2]
        self.bits.append(8.0 * frame.latent_bytes / (h * w))
        self.payload_bytes.append(len(frame.payload))
        return decoded, self.bits[-1]

    def roundtrip(self, observation: Observation) -> Observation:
        """Every camera of one observation through its stream, batched as the edge and the
        server batch them (``codec.streams.encode_cameras``); a codec error raises."""
        from codec.streams import decode_cameras, encode_cameras

        state = observation.state
        frames = _raise_first(encode_cameras(self.encoders, observation.images, state))
        images = _raise_first(decode_cameras(self.decoders, frames, state))
        for cam, frame in frames.items():
            h, w = observation.images[cam].shape[:2]
            self.bits.append(8.0 * frame.latent_bytes / (h * w))
            self.payload_bytes.append(len(frame.payload))
        return Observation(images=images, state=state, instruction=observation.instruction,
                           seq=observation.seq, task=observation.task)


def _raise_first(outcomes: dict[str, Any]) -> dict[str, Any]:
    for got in outcomes.values():
        if isinstance(got, Exception):
            raise got
    return outcomes


@dataclass
class Episode:
    seed: int
    success: bool
    steps: int
    inferences: int
    infer_ms: float  # mean per inference


def delayed_rows(actions: np.ndarray, committed: np.ndarray | None, delay: int,
                 execute: int, reanchor: bool = False) -> tuple[np.ndarray, list]:
    """A replayed robot's use of a chunk answering an observation taken ``delay`` steps
    before it arrives: the chunk as kept (shifted for ``committed`` with ``reanchor``,
    :func:`sim_client.action_queue.reanchor`) and the rows executed before the next
    observation, the committed ones first (None: the episode's first chunk, awaited)."""
    if committed is None:
        return actions, list(actions[:execute])
    if reanchor:
        actions = reanchor_chunk(actions, committed)
    return actions, [*committed, *actions[delay:execute]]


def run_episode(env, policy, seed: int, execute: int, max_steps: int,
                streams: CodecStreams | None = None, delay: int = 0,
                pass_committed: bool = False, reanchor: bool = False,
                slowdown: float = 1.0) -> Episode:
    """Observe -> infer -> execute ``execute`` actions, until success or ``max_steps``.

    ``delay`` d replays asynchronous chunking without a network: a chunk answers the
    observation of step s but reaches the robot at step s + d, so the robot meanwhile
    executes d more actions of the previous chunk (its committed prefix) and takes the
    new one from index d on, as the action queue's executed-step drop does. With
    ``pass_committed`` the observation carries that prefix for a delay-aware policy;
    with ``reanchor`` the new chunk is shifted for it as the robot's queue does
    (:func:`sim_client.action_queue.reanchor`). With ``slowdown`` each chunk is
    executed that many times slower (:func:`sim_client.action_queue.stretch`), and
    ``execute`` and ``delay`` count control steps of the stretched chunk.
    The episode's first chunk is awaited (the robot stands still), as on the robot.
    """
    env.reset(seed)
    if streams is not None:
        streams.reset()
    steps, infer_ms, previous = 0, [], None
    while steps < max_steps:
        obs = env.observe(with_images=True)
        if streams is not None:
            obs = streams.roundtrip(obs)
        # Index i of a chunk is the action due i steps after its observation.
        committed = None if previous is None else previous[execute:execute + delay]
        if committed is not None and pass_committed:
            obs = dataclasses.replace(obs, committed=committed, previous=previous[execute:])
        chunk = policy.infer(obs)
        infer_ms.append(chunk.timings.get("infer_ms", 0.0))
        actions, queue = delayed_rows(stretch(chunk.actions, slowdown), committed, delay,
                                      execute, reanchor)
        for action in queue:
            env.step(action)
            steps += 1
            if env.success():
                return Episode(seed, True, steps, len(infer_ms), float(np.mean(infer_ms)))
            if steps >= max_steps:
                break
        previous = actions
    return Episode(seed, False, steps, len(infer_ms), float(np.mean(infer_ms)))


_ROBOT = SimConfig()  # the real-time robot's defaults, which the queued replay plays


def run_queued_episode(env, policy, seed: int, max_steps: int,
                       streams: CodecStreams | None = None, delay: int = 0,
                       max_in_flight: int = 0, reanchor: bool = True,
                       look_before_grip: bool = _ROBOT.look_before_grip,
                       threshold: float = _ROBOT.chunk_size_threshold,
                       margin: int = _ROBOT.delay_margin_steps,
                       on_observe: Callable[[Observation], None] | None = None) -> Episode:
    """The real-time robot's loop on a step clock: its :class:`ActionQueue` (the robot's
    threshold and aggregation), asking rule (:meth:`ActionQueue.needs_observation` at the
    round trip plus ``margin``, up to ``max_in_flight`` observations spaced by
    :func:`may_send`, and at once when it stops to look before gripping) and stalls,
    with every answer arriving exactly ``delay`` control steps after its observation.
    What `sparc demo --run-mode realtime` does, without the wall clock's jitter and load,
    and for delays the receding-horizon replay of :func:`run_episode` cannot take (over
    half a chunk, several observations in flight). ``on_observe`` sees every observation
    the robot sends, before the policy does (`sparc dagger` labels them there)."""
    env.reset(seed)
    if streams is not None:
        streams.reset()
    queue = ActionQueue(policy.chunk_size, threshold, _ROBOT.aggregation, reanchor=reanchor,
                        look_before_grip=look_before_grip)
    max_in_flight = max_in_flight or in_flight_for(delay, policy.chunk_size)
    in_flight: list[tuple[int, int, np.ndarray]] = []  # (arrival step, executed then, chunk)
    steps = executed = 0
    infer_ms: list[float] = []
    gripper = GRIPPER_OPEN

    def arrive() -> None:  # the answers due by this step, before its action
        for answer in [a for a in in_flight if a[0] <= steps]:
            queue.add_answer(answer[2], executed - answer[1])
            in_flight.remove(answer)

    while steps < max_steps:
        arrive()
        since = executed - in_flight[-1][1] if in_flight else 0
        if (queue.looking or queue.needs_observation(delay + margin)) and may_send(
                len(in_flight), since, delay, max_in_flight, queue.looking):
            obs = env.observe(with_images=True)
            if on_observe is not None:
                on_observe(obs)
            chunk = policy.infer(streams.roundtrip(obs) if streams is not None else obs)
            infer_ms.append(chunk.timings.get("infer_ms", 0.0))
            in_flight.append((steps + delay, executed, chunk.actions))
            arrive()  # delay 0: answered before the step, as in lockstep
        action = queue.pop()
        if action is None:
            action = hold(gripper)
        else:
            executed += 1
        gripper = float(action[-1])
        env.step(action)
        steps += 1
        if env.success():
            return Episode(seed, True, steps, len(infer_ms), float(np.mean(infer_ms)))
    return Episode(seed, False, steps, len(infer_ms), float(np.mean(infer_ms)))


def play_episode(env, policy, seed: int, cfg: argparse.Namespace, max_steps: int,
                 streams: CodecStreams | None) -> Episode:
    """One episode of the protocol ``cfg`` asks for (`sparc eval`'s options)."""
    if cfg.queue:
        return run_queued_episode(env, policy, seed, max_steps, streams, delay=cfg.delay,
                                  max_in_flight=cfg.max_in_flight, reanchor=cfg.reanchor,
                                  look_before_grip=cfg.look_before_grip)
    return run_episode(env, policy, seed, cfg.execute, max_steps, streams, delay=cfg.delay,
                       pass_committed=cfg.pass_committed, reanchor=cfg.reanchor,
                       slowdown=cfg.slowdown)


_WORKER: dict[str, Any] = {}
# what a worker needs of `sparc eval`'s options to play an episode
PROTOCOL_KEYS = ("execute", "max_steps", "delay", "pass_committed", "reanchor", "slowdown",
                 "queue", "max_in_flight", "look_before_grip")


def _init_worker(policy_path: str, threads: int, codec: str | None,
                 options: dict[str, Any], guidance: str, flow_steps: int | None) -> None:
    """A worker process of ``--workers``: its own policy, codec streams and sims."""
    import torch

    torch.set_num_threads(max(1, threads))
    policy = load_eval_policy(policy_path, guidance, flow_steps)
    _WORKER.update(policy=policy, envs={},
                   streams=CodecStreams(codec, options, policy.cameras) if codec else None)


def _worker_episode(task: str, seed: int, cfg: argparse.Namespace
                    ) -> tuple[Episode, list[float], list[int]]:
    from sim_client.envs import make_env

    policy, streams = _WORKER["policy"], _WORKER["streams"]
    env = _WORKER["envs"].get(task)
    if env is None:
        env = _WORKER["envs"][task] = make_env(task, image_size=policy.image_size, seed=seed)
    if streams is not None:
        streams.reset_counters()
    ep = play_episode(env, policy, seed, cfg, cfg.max_steps or env.horizon, streams)
    return ep, (streams.bits if streams else []), (streams.payload_bytes if streams else [])


def load_eval_policy(path: str, guidance: str = "none", flow_steps: int | None = None):
    """The policy to evaluate, with inference-time RTC guidance switched on and its Euler
    steps changed if asked (the server's ``--policy-options``)."""
    from server.policy import load_policy
    from server.serving import with_options

    policy = load_policy(path)
    options = {**({"guidance": guidance} if guidance != "none" else {}),
               **({"flow_steps": flow_steps} if flow_steps is not None else {})}
    return with_options(policy, options) if options else policy


def policy_flow_steps(policy) -> int | None:
    """The Euler steps ``policy`` samples with (None for a policy that has none)."""
    return getattr(getattr(policy, "config", None), "flow_steps", None)


def _indexed_episode(task: str, cfg: argparse.Namespace, index: int
                     ) -> tuple[int, tuple[Episode, list[float], list[int]]]:
    return index, _worker_episode(task, cfg.seed + index, cfg)


def _parallel_episodes(task: str, cfg: argparse.Namespace,
                       streams: CodecStreams | None) -> tuple[list[Episode], int]:
    """Episodes of ``task`` over ``cfg.workers`` processes, in seed order; each worker keeps
    its policy and sim across episodes. Codec figures land in ``streams``' counters.

    SIGTERM (and Ctrl-C) stop the workers with it: killed alone, a parent left them
    running their episodes on the CPUs of whatever was measured next."""
    import functools
    import multiprocessing

    from sim_client.envs import TASKS

    codec = streams.name if streams is not None else None
    options = streams.options if streams is not None else {}
    ctx = multiprocessing.get_context("spawn")  # torch and MuJoCo do not survive fork
    protocol = argparse.Namespace(**{k: v for k, v in vars(cfg).items()
                                     if k in (*PROTOCOL_KEYS, "seed")})
    done: dict[int, tuple] = {}
    with sigterm_interrupts(), ctx.Pool(cfg.workers, initializer=_init_worker,
                                         initargs=(str(cfg.policy), cfg.threads, codec,
                                                   options, cfg.guidance,
                                                   cfg.flow_steps)) as pool:
        results = pool.imap_unordered(functools.partial(_indexed_episode, task, protocol),
                                      range(cfg.episodes))
        bar = tqdm(results, total=cfg.episodes, desc=f"eval {task}", unit="ep",
                   file=sys.stderr)
        for index, result in bar:
            done[index] = result
            bar.set_postfix(success=f"{sum(r[0].success for r in done.values())}/{len(done)}")
    episodes = [done[i][0] for i in sorted(done)]
    if streams is not None:
        for i in sorted(done):
            streams.bits += done[i][1]
            streams.payload_bytes += done[i][2]
    return episodes, cfg.max_steps or TASKS[task].horizon


def evaluate_task(task: str, policy, cfg: argparse.Namespace,
                  streams: CodecStreams | None) -> dict[str, Any]:
    from sim_client.envs import make_env

    t0 = time.perf_counter()
    episodes: list[Episode] = []
    if streams is not None:
        streams.reset_counters()
    if getattr(cfg, "workers", 1) > 1:
        episodes, max_steps = _parallel_episodes(task, cfg, streams)
    else:
        env = make_env(task, image_size=policy.image_size, seed=cfg.seed)
        try:
            max_steps = cfg.max_steps or env.horizon
            bar = tqdm(range(cfg.episodes), desc=f"eval {task}", unit="ep", file=sys.stderr)
            for i in bar:
                ep = play_episode(env, policy, cfg.seed + i, cfg, max_steps, streams)
                episodes.append(ep)
                bar.set_postfix(success=f"{sum(e.success for e in episodes)}/{len(episodes)}")
        finally:
            env.close()
    k, n = sum(e.success for e in episodes), len(episodes)
    lo, hi = wilson_interval(k, n)
    result = {
        "successes": k, "episodes": n, "success_rate": k / n if n else 0.0,
        "wilson95": [lo, hi], "seeds": [cfg.seed, cfg.seed + n - 1],
        "max_steps": max_steps,
        "mean_steps_success": float(np.mean([e.steps for e in episodes if e.success]))
        if k else None,
        "infer_ms_mean": float(np.mean([e.infer_ms for e in episodes])) if n else None,
        "wall_s": round(time.perf_counter() - t0, 1),
        "per_episode": [asdict(e) for e in episodes],
    }
    if streams is not None:
        result["mean_bpp"] = float(np.mean(streams.bits)) if streams.bits else None
        result["mean_payload_bytes"] = (float(np.mean(streams.payload_bytes))
                                        if streams.payload_bytes else None)
        result["frames_coded"] = len(streams.bits)
    return result


def format_table(results: dict[str, dict[str, Any]], with_bpp: bool) -> str:
    head = f"{'task':<14}{'success':>9}{'rate':>8}{'95% CI':>17}"
    head += f"{'bpp':>9}" if with_bpp else ""
    lines = [head, "-" * len(head)]
    for task, r in results.items():
        lo, hi = r["wilson95"]
        line = (f"{task:<14}{r['successes']:>4}/{r['episodes']:<4}{100 * r['success_rate']:>7.1f}%"
                f"   [{100 * lo:5.1f}, {100 * hi:5.1f}]")
        if with_bpp:
            line += f"{r['mean_bpp']:>9.4f}" if r.get("mean_bpp") is not None else f"{'-':>9}"
        lines.append(line)
    return "\n".join(lines)


def add_protocol_arguments(parser: argparse.ArgumentParser, episodes: int = 50,
                           workers: int = 1) -> None:
    """The closed-loop protocol's options, shared by `sparc eval` and `sparc bench sweep`:
    policy, tasks, seeds, chunk execution, replayed delay and its handling, processes."""
    parser.add_argument("--policy", default=str(DEFAULT_POLICY),
                        help="policy checkpoint (.safetensors with its .json) or run directory")
    parser.add_argument("--task", default="all",
                        help="lift, stack, pickplacecan, a comma list, or all")
    parser.add_argument("--episodes", type=int, default=episodes, help="episodes per task")
    parser.add_argument("--seed", type=int, default=42, help="episode i uses seed SEED + i")
    parser.add_argument("--execute", type=int, default=8,
                        help="actions executed from each chunk before re-planning")
    parser.add_argument("--max-steps", type=int, default=0,
                        help="cap on control steps per episode (0: the task's horizon)")
    parser.add_argument("--delay", type=int, default=0,
                        help="replay asynchronous chunking: each chunk reaches the robot this "
                             "many control steps after its observation (0: lockstep)")
    parser.add_argument("--committed", choices=("auto", "pass", "drop"), default="auto",
                        help="with --delay, give the policy the actions the robot is committed "
                             "to (auto: when the policy was trained for the delay)")
    parser.add_argument("--reanchor", action=argparse.BooleanOptionalAction, default=True,
                        help="with --delay, shift each chunk by the pose its skipped rows "
                             "would have moved and the committed actions did not, as the "
                             "real-time robot does (files made before this option existed "
                             "are --no-reanchor)")
    parser.add_argument("--slowdown", type=float, default=1.0,
                        help="execute each chunk this many times slower (its path stretched "
                             "in time); --execute and --delay count the stretched rows")
    parser.add_argument("--queue", action="store_true",
                        help="with --delay: play the real-time robot's queue on a step clock "
                             "(its asking rule, --max-in-flight, stalls) instead of executing "
                             "--execute actions per chunk; --delay may then reach the chunk")
    parser.add_argument("--max-in-flight", type=int, default=0,
                        help="with --queue: observations awaiting their answer at once (0, as "
                             "the robot: as many as the delay needs, one up to half a chunk)")
    parser.add_argument("--look-before-grip", action=argparse.BooleanOptionalAction,
                        default=_ROBOT.look_before_grip,
                        help="with --queue: stop before a gripper change planned from an "
                             "older pose, and make it from a plan of the still pose, as the "
                             "robot does (files made before this option are --no-look-before-grip)")
    parser.add_argument("--guidance", choices=("none", "rtc"), default="none",
                        help="with --delay: rtc steers a policy trained without delays towards "
                             "its committed actions and previous chunk (inference-time RTC)")
    parser.add_argument("--flow-steps", type=int, default=None,
                        help="Euler steps of a flow policy's sampling (default: its manifest's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for inference")
    parser.add_argument("--workers", type=int, default=workers,
                        help="episodes in parallel over this many processes (each with "
                             "--threads torch threads, its own policy and sims)")


def check_protocol(args: argparse.Namespace, policy) -> None:
    """Refuse a protocol the policy cannot run, and set ``args.pass_committed``: whether
    the replayed committed actions go to the policy."""
    if args.episodes < 1 or args.execute < 1:
        raise EvalError("--episodes and --execute must be positive")
    if args.slowdown < 1.0:
        raise EvalError(f"--slowdown must be >= 1, got {args.slowdown}")
    if args.queue:
        _check_queue(args, policy)
        return
    rows = max(1, round(policy.chunk_size * args.slowdown))  # a chunk as executed
    if args.execute > rows:
        raise EvalError(f"--execute {args.execute} exceeds the chunk size {rows}")
    if not 0 <= args.delay <= args.execute or args.execute + args.delay > rows:
        raise EvalError(f"--delay {args.delay} must be in [0, --execute {args.execute}] and "
                        f"leave execute + delay <= the chunk size {rows}")
    # What the policy takes: its trained max_delay, or with RTC guidance a chunk less one.
    max_delay = getattr(policy, "max_committed", getattr(policy, "max_delay", 0))
    if args.committed == "pass" and args.delay > max_delay:
        raise EvalError(f"--committed pass: the policy conditions on at most {max_delay} "
                        f"committed actions, --delay is {args.delay}")
    if args.committed == "pass" and args.slowdown != 1.0:
        raise EvalError("--committed pass: a policy conditions on actions of its own steps, "
                        "not on a chunk stretched by --slowdown")
    args.pass_committed = args.delay > 0 and args.slowdown == 1.0 and (
        args.committed == "pass" or (args.committed == "auto" and args.delay <= max_delay))


def _check_queue(args: argparse.Namespace, policy) -> None:
    """The options `--queue` takes: a delay the chunk outlasts, no stretch, no prefix."""
    if args.max_in_flight < 0:
        raise EvalError(f"--max-in-flight must be 0 (auto) or more, got {args.max_in_flight}")
    if not 0 <= args.delay < policy.chunk_size:
        raise EvalError(f"--queue: --delay {args.delay} must be in [0, the chunk size "
                        f"{policy.chunk_size})")
    if args.slowdown != 1.0 or args.committed == "pass" or args.guidance != "none":
        raise EvalError("--queue plays the shipped robot's queue: no --slowdown, "
                        "--committed pass or --guidance")
    args.pass_committed = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_protocol_arguments(parser)
    parser.add_argument("--codec", default=None, help="pass every frame through this codec")
    parser.add_argument("--codec-option", action="append", default=[], metavar="KEY=VALUE",
                        help="codec constructor option, repeatable (e.g. quality=50)")
    parser.add_argument("--json", type=pathlib.Path, default=None, help="write results here")


def _tasks(spec: str) -> list[str]:
    from sim_client.envs import TASKS

    tasks = list(TASKS) if spec == "all" else [t.strip() for t in spec.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown or not tasks:
        raise EvalError(f"unknown task(s) {unknown or spec!r}; known: {sorted(TASKS)} or all")
    return tasks


def evaluate(args: argparse.Namespace) -> dict[str, Any]:
    import torch


    tasks = _tasks(args.task)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    policy = load_eval_policy(args.policy, args.guidance, args.flow_steps)
    check_protocol(args, policy)
    options = parse_codec_options(args.codec_option)
    streams = CodecStreams(args.codec, options, policy.cameras) if args.codec else None
    t0 = time.perf_counter()
    results = {task: evaluate_task(task, policy, args, streams) for task in tasks}
    return {
        "policy": str(args.policy), "model_id": policy.model_id,
        "weights_hash": policy.weights_hash,
        "codec": streams.identity() if streams is not None else None,
        "seed": args.seed, "episodes_per_task": args.episodes, "execute": args.execute,
        "image_size": policy.image_size, "lockstep": args.delay == 0, "delay": args.delay,
        "committed_passed": args.pass_committed, "max_delay": getattr(policy, "max_delay", 0),
        "guidance": args.guidance, "reanchor": args.reanchor, "slowdown": args.slowdown,
        **({"queue": True, "max_in_flight": args.max_in_flight,
            "look_before_grip": args.look_before_grip} if args.queue else {}),
        "flow_steps": policy_flow_steps(policy),
        "wall_s": round(time.perf_counter() - t0, 1),
        "argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]],
        "tasks": results,
    }


def run(args: argparse.Namespace) -> int:
    report = evaluate(args)
    print(format_table(report["tasks"], with_bpp=report["codec"] is not None))
    print(f"policy {report['policy']} ({report['weights_hash'][:12]}), "
          f"{report['episodes_per_task']} episodes/task from seed {report['seed']}, "
          f"{report['wall_s']:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        log.info("wrote %s", args.json)
    return 0

