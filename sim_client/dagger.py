"""`sparc dagger`: the policy drives under a replayed delay; the expert labels each
observation it reaches.

`sparc corrections` labels the demos' own states. A policy behind a delay leaves
them: it grasps a little off-centre, carries the cube somewhere else, and from
there it has seen no example. Here the policy runs episodes as `sparc eval
--delay d` replays them (each chunk takes effect d steps after its observation,
the robot executing the previous chunk's committed rows meanwhile), and at every
observation a second sim continues from the robot's state: the committed prefix,
then an expert re-planned there (:meth:`Expert.resume`) for the chunk's remaining
rows. Each sample keeps its own rendered frames, so a corrections file written
here trains without a demo file (`sparc train policy --corrections`).

With ``--robot queue`` the real-time robot drives instead, on the step clock of
`sparc eval --queue` (its action queue, re-anchoring, looking before gripping, every
answer ``d`` steps late), and each observation it sends is labelled with the expert
re-planned from that state: a whole chunk, no committed prefix, the target of a
policy that plans from what it sees and leaves the delay to the queue.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import multiprocessing
import pathlib
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

import h5py
import numpy as np
from tqdm import tqdm

from sim_client.corrections import expert_rows
from sim_client.evaluate import delayed_rows
from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args

log = logging.getLogger(__name__)


ROBOTS = ("replay", "queue")


@dataclass
class DaggerConfig:
    task: str = field(default="stack", metadata={"help": "task the policy drives"})
    episodes: int = field(default=60, metadata={"help": "episodes (seeds from --seed-base)"})
    seed_base: int = field(default=5000, metadata={
        "help": "first episode seed (keep clear of the eval seeds 42+ and the demos' 1000+)"})
    delays: list[int] = field(default_factory=lambda: [2, 4, 6, 8], metadata={
        "help": "replayed delays, one per episode in turn"})
    execute: int = field(default=8, metadata={"help": "rows a chunk runs before re-planning "
                                                      "(--robot replay)"})
    robot: str = field(default="replay", metadata={
        "help": "who drives: replay (the receding-horizon replay of `sparc eval --delay`, "
                "the committed prefix passed to the policy) or queue (the real-time robot "
                "on the step clock of `sparc eval --queue`, labels without a prefix)",
        "choices": ROBOTS})
    policy: str = field(default="", metadata={"help": "the policy that drives (default: "
                                                      "shipped); with --robot replay it must "
                                                      "condition on --delays"})
    seeds: list[int] = field(default_factory=list, metadata={
        "help": "these episode seeds instead of --episodes from --seed-base (e.g. those "
                "whose objects start where the policy fails; keep clear of the eval seeds)"})
    out: str = field(default="data/dagger/{task}.hdf5", metadata={"help": "HDF5 file"})
    workers: int = field(default=2, metadata={"help": "episodes in parallel over N processes"})

    def validate(self) -> None:
        if self.episodes < 1 or self.workers < 1 or self.execute < 1:
            raise ConfigError("--episodes, --workers and --execute must be positive")
        if not self.delays or min(self.delays) < 0:
            raise ConfigError(f"--delays must be non-negative, got {self.delays}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"--seeds repeats a seed: {self.seeds}")

    def schedule(self) -> list[tuple[int, int]]:
        """(seed, delay) per rollout: --seeds, else --episodes seeds from --seed-base, the
        delays in turn."""
        seeds = self.seeds or [self.seed_base + i for i in range(self.episodes)]
        return [(s, self.delays[i % len(self.delays)]) for i, s in enumerate(seeds)]


@dataclass
class Rollout:
    seed: int
    delay: int
    success: bool
    images: dict[str, np.ndarray]  # camera -> (M, H, W, 3) uint8, one per observation
    state: np.ndarray  # (M, STATE_DIM)
    actions: np.ndarray  # (M, chunk, 7): the committed prefix, then the expert's rows
    delays: np.ndarray  # (M,) prefix length (0 for the episode's first chunk)


def rollout(env, branch, policy, seed: int, delay: int, execute: int) -> Rollout:
    """One episode driven by ``policy`` under ``delay``, every observation labelled."""
    from sim_client.experts import Expert

    env.reset(seed)
    frames, states, labels, delays = [], [], [], []
    chunk, steps, previous, success = policy.chunk_size, 0, None, False
    while steps < env.horizon and not success:
        obs = env.observe(with_images=True)
        committed = None if previous is None else previous[execute:execute + delay]
        prefix = np.zeros((0, 7), np.float32) if committed is None else committed
        # One seed per episode: every observation's re-plan draws the same hover heights,
        # grasp offsets and speed, so neighbouring labels follow one plan, as a demo does.
        expert = Expert(env.task, seed)
        frames.append(obs.images)
        states.append(obs.state)
        labels.append(expert_rows(branch, env.snapshot(), prefix, expert, chunk - len(prefix),
                                  resume=True))
        delays.append(len(prefix))
        if committed is not None and len(committed):
            obs = dataclasses.replace(obs, committed=committed, previous=previous[execute:])
        # The naive robot, as the rounds so far were collected (no re-anchoring).
        actions, queue = delayed_rows(policy.infer(obs).actions, committed, delay, execute)
        for action in queue:
            env.step(action)
            steps += 1
            if env.success():
                success = True
                break
            if steps >= env.horizon:
                break
        previous = actions
    return Rollout(seed, delay, success,
                   {c: np.stack([f[c] for f in frames]) for c in frames[0]},
                   np.stack(states), np.stack(labels), np.array(delays, np.int64))


def queued_rollout(env, branch, policy, seed: int, delay: int) -> Rollout:
    """One episode of the real-time robot on the step clock, answers ``delay`` steps late
    (:func:`sim_client.evaluate.run_queued_episode`), every observation it sends labelled
    with a chunk of the expert re-planned there."""
    from sim_client.evaluate import run_queued_episode
    from sim_client.experts import Expert

    frames, states, labels = [], [], []
    no_prefix = np.zeros((0, 7), np.float32)

    def label(obs) -> None:
        frames.append(obs.images)
        states.append(obs.state)
        # One seed per episode, as in rollout().
        labels.append(expert_rows(branch, env.snapshot(), no_prefix, Expert(env.task, seed),
                                  policy.chunk_size, resume=True))

    episode = run_queued_episode(env, policy, seed, env.horizon, delay=delay,
                                 on_observe=label)
    return Rollout(seed, delay, episode.success,
                   {c: np.stack([f[c] for f in frames]) for c in frames[0]},
                   np.stack(states), np.stack(labels), np.zeros(len(states), np.int64))


_WORKER: dict = {}


def _init_worker(policy_path: str) -> None:
    import torch

    from server.policy import load_policy

    torch.set_num_threads(1)
    _WORKER.update(policy=load_policy(policy_path), envs=None)


def _worker(task: str, seed: int, delay: int, execute: int, robot: str) -> Rollout:
    from sim_client.envs import make_env

    policy = _WORKER["policy"]
    if _WORKER["envs"] is None:
        _WORKER["envs"] = (make_env(task, image_size=policy.image_size, seed=0),
                           make_env(task, image_size=policy.image_size, seed=0, render=False))
    if robot == "queue":
        return queued_rollout(*_WORKER["envs"], policy, seed, delay)
    return rollout(*_WORKER["envs"], policy, seed, delay, execute)


def write(out: h5py.File, r: Rollout, task: str, instruction: str) -> None:
    g = out.create_group(f"rollout_{r.seed}")
    g.attrs.update(task=task, instruction=instruction, seed=r.seed, delay=r.delay,
                   success=r.success)
    for cam, images in r.images.items():
        g.create_dataset(f"images/{cam}", data=images, compression="lzf")
    g["state"] = r.state
    g["actions"] = r.actions
    g["delay"] = r.delays
    g["step"] = np.arange(len(r.state), dtype=np.int64)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, DaggerConfig)


def run(args: argparse.Namespace) -> int:
    from server import DEFAULT_POLICY
    from server.policy import load_policy
    from sim_client.envs import TASKS

    cfg = dataclass_from_args(DaggerConfig, args)
    cfg.validate()
    if cfg.task not in TASKS:
        raise ConfigError(f"unknown task {cfg.task!r}; known: {sorted(TASKS)}")
    policy_path = cfg.policy or str(DEFAULT_POLICY)
    policy = load_policy(policy_path)
    if cfg.robot == "replay" and max(cfg.delays) > policy.max_delay:
        raise ConfigError(f"the policy conditions on at most {policy.max_delay} committed "
                          f"actions; --delays asks for {max(cfg.delays)}")
    path = pathlib.Path(cfg.out.format(task=cfg.task))
    path.parent.mkdir(parents=True, exist_ok=True)
    schedule = cfg.schedule()
    with h5py.File(path, "a") as out:
        for key, value in {"policy": policy.weights_hash, "execute": cfg.execute,
                           "task": cfg.task, "robot": cfg.robot}.items():
            if key in out.attrs and out.attrs[key] != value:
                raise ConfigError(f"{path} was made with {key}={out.attrs[key]}, not {value}")
            out.attrs[key] = value
        todo = [(s, d) for s, d in schedule if f"rollout_{s}" not in out]
        ctx = multiprocessing.get_context("spawn")  # torch and MuJoCo do not survive fork
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(policy_path,)) as pool:
            futures = [pool.submit(_worker, cfg.task, s, d, cfg.execute, cfg.robot)
                       for s, d in todo]
            bar = tqdm(as_completed(futures), total=len(schedule),
                       initial=len(schedule) - len(todo),
                       desc=f"dagger {cfg.task}", unit="ep", file=sys.stderr)
            for fut in bar:
                write(out, fut.result(), cfg.task, TASKS[cfg.task].instruction)
                out.flush()
        wins = sum(bool(out[g].attrs["success"]) for g in out)
        print(f"{path}: {len(out)} rollouts, {wins} successes, "
              f"{sum(len(out[g]['state']) for g in out)} labelled observations")
    return 0
