"""`sparc corrections`: expert chunks for the states a robot behind a delay reaches.

A robot that gets its chunk d control steps after the observation has meanwhile
executed d actions of an older plan (its committed prefix). The scripted experts
act at once, so a chunk cloned from their demos front-loads its motion into the
first rows, exactly the rows a delay cuts off: the older plan's late rows hold
still, the new chunk's kept rows assume the move was made, and the robot lags
further behind with every chunk (Stack, 4 steps: 0/10 against 9/10 in lockstep).

This replays each demonstration with its own expert (same seed, same sim, checked
against the recorded states) and branches every ``every`` steps into a second sim:
it executes a committed prefix of d actions there and lets a copy of the expert,
in its phase at that step, act the chunk's remaining rows from the state reached.
The sample is (the demo's frame, prefix + expert rows, d): training on it teaches a
delay-conditioned policy to finish what a prefix left undone. Prefixes are drawn
from what real time produces:

- ``policy``: rows ``execute`` .. ``execute + d`` of the policy's chunk for the
  frame ``execute`` steps earlier (the previous chunk's tail, as the queue runs it);
- ``hold``: the arm still, the gripper as last commanded (a robot that stalled);
- ``slow``: the demo's own next actions, arm motion scaled by a factor in [0, 0.7).

Per demo one group of ``step``, ``delay``, ``kind`` and ``actions`` (M, chunk, 7);
images and state stay in the demo file, which training reads alongside.
"""

from __future__ import annotations

import argparse
import copy
import logging
import multiprocessing
import os
import pathlib
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

import h5py
import numpy as np
from tqdm import tqdm

from sparc_stream.config import (
    ConfigError,
    add_dataclass_arguments,
    dataclass_from_args,
    expand_patterns,
)
from sparc_stream.dataset import read_env_args

log = logging.getLogger(__name__)

KINDS = ("policy", "hold", "slow")
KIND_WEIGHTS = (0.5, 0.25, 0.25)
# The replay must stay on the recorded trajectory (the frames are the demo's).
MAX_STATE_ERROR = 1e-5


@dataclass
class CorrectionsConfig:
    data: list[str] = field(default_factory=list, metadata={
        "help": "demonstration HDF5 files recorded by `sparc record`, e.g. data/demos_*.hdf5"})
    out: str = field(default="data/corrections", metadata={
        "help": "directory; one corrections file per demo file, under the same name"})
    policy: str = field(default="", metadata={
        "help": "policy whose chunk tails make the 'policy' prefixes (default: shipped)"})
    max_delay: int = field(default=8, metadata={"help": "delays d are drawn from 1..D"})
    execute: int = field(default=8, metadata={
        "help": "rows a chunk runs before the next observation (the previous chunk's tail "
                "starts there)"})
    every: int = field(default=2, metadata={"help": "branch at every N-th step of a demo"})
    seed: int = field(default=0, metadata={"help": "seed of delays, kinds and slow factors"})
    workers: int = field(default=2, metadata={"help": "demos in parallel over N processes"})
    max_demos: int = field(default=0, metadata={"help": "demos per file (0: all)"})

    def validate(self) -> None:
        if not self.data:
            raise ConfigError("--data names no demonstration files")
        for name in ("max_delay", "execute", "every", "workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be positive")


@dataclass
class DemoCorrections:
    name: str
    step: np.ndarray  # (M,) frame of the demo the sample observes
    delay: np.ndarray  # (M,) committed prefix length d
    kind: np.ndarray  # (M,) index into KINDS
    actions: np.ndarray  # (M, chunk, 7): d prefix actions, then the expert's rows


def _prefix(kind: str, d: int, step: int, actions: np.ndarray, tail: np.ndarray | None,
            rng: np.random.Generator) -> np.ndarray:
    if kind == "policy":
        return np.asarray(tail[:d], np.float32)
    if kind == "hold":
        out = np.zeros((d, actions.shape[1]), np.float32)
        out[:, 6] = actions[step - 1, 6] if step > 0 else -1.0
        return out
    idx = np.minimum(np.arange(step, step + d), len(actions) - 1)
    out = actions[idx].copy()
    out[:, :6] *= rng.uniform(0.0, 0.7)
    return out


def expert_rows(branch, snap, prefix: np.ndarray, expert, n: int,
                resume: bool = False) -> np.ndarray:
    """In ``branch`` from ``snap``: execute ``prefix``, then let ``expert`` (not used
    elsewhere: pass a copy) act ``n`` steps, re-planned where the prefix left the robot
    if ``resume`` (:meth:`Expert.resume`); the prefix and the expert's rows, (d + n, 7)."""
    branch.restore(snap)
    for action in prefix:
        branch.step(action)
    if resume:
        expert.resume(branch)
    rows = []
    for _ in range(n):
        action = expert.act(branch)
        rows.append(action.astype(np.float32))
        branch.step(action)
    return np.concatenate([np.asarray(prefix, np.float32).reshape(-1, 7), np.stack(rows)])


def correct_demo(env, branch, policy, demo, states: np.ndarray, cfg: CorrectionsConfig,
                 chunk: int, *, gain: float) -> DemoCorrections:
    """Replay ``demo`` with its expert, at the ``gain`` it was recorded with, in ``env``
    and branch into ``branch`` (same task)."""
    from sim_client.experts import Expert
    from sparc_stream.types import Observation

    if demo.seed is None:
        raise ConfigError(f"{demo.name}: no seed recorded, its expert cannot be replayed")
    env.reset(int(demo.seed))
    expert = Expert(demo.task, int(demo.seed), gain)
    expert.reset(env)
    rng = np.random.default_rng([cfg.seed, int(demo.seed)])
    rows: list[tuple[int, int, int, np.ndarray]] = []
    tails: dict[int, np.ndarray] = {}
    for step in range(len(demo)):
        err = float(np.max(np.abs(env.sim_state()[1:] - states[step][1:])))
        if err > MAX_STATE_ERROR:
            raise ConfigError(f"{demo.name}: the replay left the recorded trajectory at step "
                              f"{step} (state error {err:.2g}); record and replay must run "
                              f"the same robosuite and MuJoCo")
        if step % cfg.every == 0:
            d = int(rng.integers(1, cfg.max_delay + 1))
            kind = KINDS[rng.choice(len(KINDS), p=KIND_WEIGHTS)]
            if kind == "policy" and step < cfg.execute:
                kind = "hold"  # no previous chunk yet: the robot waited standing still
            tail = None
            if kind == "policy":
                source = step - cfg.execute
                if source not in tails:
                    obs = Observation(images={c: demo.images[c][source] for c in demo.images},
                                      state=demo.state[source], instruction=demo.instruction)
                    tails[source] = policy.infer(obs).actions[cfg.execute:]
                tail = tails[source]
                d = min(d, len(tail))
            prefix = _prefix(kind, d, step, demo.actions, tail, rng)
            chunk_rows = expert_rows(branch, env.snapshot(), prefix, copy.deepcopy(expert),
                                     chunk - d)
            rows.append((step, d, KINDS.index(kind), chunk_rows))
        action = expert.act(env)
        env.step(action)
    return DemoCorrections(
        demo.name, np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows],
                                                                       np.int64),
        np.array([r[2] for r in rows], np.int64), np.stack([r[3] for r in rows]))


_WORKER: dict = {}


def _init_worker(policy_path: str) -> None:
    import torch

    from server.policy import load_policy

    torch.set_num_threads(1)
    _WORKER.update(policy=load_policy(policy_path), envs={})


def _worker(path: str, name: str, cfg: CorrectionsConfig, gain: float) -> DemoCorrections:
    from sim_client.envs import make_env
    from sparc_stream.dataset import read_demo

    demo = read_demo(path, name)
    policy = _WORKER["policy"]
    envs = _WORKER["envs"].get(demo.task)
    if envs is None:
        envs = _WORKER["envs"][demo.task] = tuple(
            make_env(demo.task, image_size=policy.image_size, seed=0, render=False)
            for _ in range(2))
    with h5py.File(path, "r") as f:
        states = np.asarray(f["data"][name]["states"], np.float64)
    return correct_demo(envs[0], envs[1], policy, demo, states, cfg, policy.chunk_size,
                        gain=gain)


def write(out: h5py.File, corrections: DemoCorrections) -> None:
    g = out.create_group(corrections.name)
    for key in ("step", "delay", "kind", "actions"):
        g.create_dataset(key, data=getattr(corrections, key))


def output_path(cfg: CorrectionsConfig, source: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(cfg.out) / pathlib.Path(source).name


def run_file(cfg: CorrectionsConfig, source: pathlib.Path, policy_path: str,
             policy_hash: str, chunk: int) -> pathlib.Path:
    """Corrections for one demo file; demos already in the output are kept (resume)."""
    with h5py.File(source, "r") as f:
        names = sorted(f["data"].keys(), key=lambda n: int(n.split("_")[-1]))
    # `sparc record --gain` keeps the expert's gain with the file's env_args.
    gain = float(read_env_args(source).get("expert_gain", 1.0))
    if cfg.max_demos:
        names = names[:cfg.max_demos]
    path = output_path(cfg, source)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as out:
        attrs = {"source": str(source), "policy": policy_hash, "max_delay": cfg.max_delay,
                 "execute": cfg.execute, "every": cfg.every, "seed": cfg.seed, "chunk": chunk,
                 "kinds": ",".join(KINDS)}
        for key, value in attrs.items():
            if key in out.attrs and out.attrs[key] != value:
                raise ConfigError(f"{path} was made with {key}={out.attrs[key]}, not {value}; "
                                  f"remove it or choose another --out")
            out.attrs[key] = value
        todo = [n for n in names if n not in out]
        ctx = multiprocessing.get_context("spawn")  # torch and MuJoCo do not survive fork
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_init_worker,
                                 initargs=(policy_path,)) as pool:
            futures = [pool.submit(_worker, str(source), n, cfg, gain) for n in todo]
            bar = tqdm(as_completed(futures), total=len(names), initial=len(names) - len(todo),
                       desc=f"corrections {source.name}", unit="demo", file=sys.stderr)
            for fut in bar:
                write(out, fut.result())
                out.flush()
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, CorrectionsConfig)


def run(args: argparse.Namespace) -> int:
    from server import DEFAULT_POLICY
    from server.policy import load_policy

    cfg = dataclass_from_args(CorrectionsConfig, args)
    cfg.validate()
    policy_path = cfg.policy or str(DEFAULT_POLICY)
    policy = load_policy(policy_path)
    if cfg.execute + cfg.max_delay > policy.chunk_size:
        raise ConfigError(f"--execute {cfg.execute} + --max-delay {cfg.max_delay} exceeds the "
                          f"policy's chunk of {policy.chunk_size}")
    for source in expand_patterns(cfg.data):
        if not source.exists():
            raise ConfigError(f"no demonstration file {source}")
        path = run_file(cfg, source, policy_path, policy.weights_hash, policy.chunk_size)
        print(f"{source} -> {path}")
    return 0
