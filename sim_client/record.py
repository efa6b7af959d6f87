"""`sparc record`: scripted-expert demonstrations, cameras rendered every step, to HDF5.

Only successful episodes are kept: seeds run upward from ``--seed-base`` until
``--episodes`` successes (or ``--max-attempts`` episodes) per task. With
``--workers N`` each of N processes takes every N-th seed and records its share
into a part file; the parts are then merged, ordered by seed, into ``--out``.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args
from sparc_stream.dataset import DemoWriter

log = logging.getLogger(__name__)

TASK_CHOICES = ("lift", "stack", "pickplacecan", "all")


@dataclass
class RecordConfig:
    task: str = field(default="all", metadata={
        "help": "task to record, or all", "choices": TASK_CHOICES})
    episodes: int = field(default=60, metadata={"help": "successful episodes to keep per task"})
    out: str = field(default="data/demos_{task}.hdf5", metadata={
        "help": "HDF5 file; '{task}' in it gives one file per task, else one file for all"})
    image_size: int = field(default=128, metadata={"help": "camera images are S x S pixels"})
    seed_base: int = field(default=1000, metadata={
        "help": "first episode seed (policy eval seeds start at 42: keep them disjoint)"})
    max_attempts: int | None = field(default=None, metadata={
        "help": "stop after this many episodes per task (None: 2 x episodes + 10)"})
    workers: int = field(default=1, metadata={
        "help": "recording processes per task, each on every N-th seed"})
    compression: str = field(default="gzip", metadata={
        "help": "HDF5 compression of the images", "choices": ("gzip", "lzf", "none")})
    gain: float = field(default=1.0, metadata={
        "help": "scales the expert's position and orientation gains (1: deadbeat, as the "
                "shipped demos; 0.3 keeps Stack under an 8-step feedback delay)"})

    def validate(self) -> None:
        if not self.gain > 0:
            raise ConfigError(f"gain must be positive, got {self.gain}")
        for name in ("episodes", "image_size", "workers"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.max_attempts is not None and self.max_attempts < self.episodes:
            raise ConfigError(f"max_attempts ({self.max_attempts}) is below episodes "
                              f"({self.episodes})")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, RecordConfig)


def record_task(task: str, writer: DemoWriter, episodes: int, image_size: int,
                seed_base: int, max_attempts: int, seed_stride: int = 1,
                position: int = 0, gain: float = 1.0) -> dict:
    """Record ``episodes`` successful demos of ``task`` into ``writer``, trying seeds
    ``seed_base, seed_base + seed_stride, ...``; returns the counts."""
    from sim_client.envs import make_env
    from sim_client.experts import Expert, run_episode

    env = make_env(task, image_size=image_size, seed=seed_base)
    kept = failed = steps = 0
    start = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"record {task}", unit="demo", position=position)
    seed = seed_base
    try:
        while kept < episodes and kept + failed < max_attempts:
            ep = run_episode(env, Expert(task, seed, gain), seed, record=True, with_images=True)
            steps += ep.steps
            if ep.success:
                writer.add(task, env.instruction,
                           images={c: np.stack([o.images[c] for o in ep.observations])
                                   for c in env.cameras},
                           state=np.stack([o.state for o in ep.observations]),
                           actions=np.stack(ep.actions), rewards=np.asarray(ep.rewards),
                           seed=seed, states=np.stack(ep.states))
                kept += 1
                bar.update(1)
            else:
                failed += 1
                log.info("%s seed %d failed after %d steps", task, seed, ep.steps)
            rate = steps / (time.perf_counter() - start)
            bar.set_postfix(failed=failed, steps_per_s=f"{rate:.1f}")
            seed += seed_stride
    finally:
        bar.close()
        env.close()
    seconds = time.perf_counter() - start
    return {"task": task, "kept": kept, "failed": failed, "steps": steps,
            "seconds": round(seconds, 1), "steps_per_s": round(steps / max(seconds, 1e-9), 2)}


def _record_part(task: str, path: str, meta: dict, compression: str | None, episodes: int,
                 image_size: int, seed_base: int, max_attempts: int, stride: int,
                 position: int, gain: float) -> dict:
    """One worker process: its share of the demos, into its own part file."""
    logging.basicConfig(level=logging.WARNING)
    with DemoWriter(path, meta, compression=compression) as w:
        return record_task(task, w, episodes, image_size, seed_base, max_attempts,
                           seed_stride=stride, position=position, gain=gain)


def record_parallel(task: str, writer: DemoWriter, workers: int, episodes: int,
                    image_size: int, seed_base: int, max_attempts: int,
                    compression: str | None, gain: float = 1.0) -> dict:
    """Split ``episodes`` over ``workers`` processes on interleaved seeds, then merge."""
    shares = [episodes // workers + (k < episodes % workers) for k in range(workers)]
    parts = [f"{writer.path}.part{k}" for k in range(workers)]
    # spawn: each worker builds its own MuJoCo model and GL context from scratch.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        futures = [pool.submit(_record_part, task, parts[k], writer.env_args, compression,
                               shares[k], image_size, seed_base + k,
                               -(-max_attempts // workers), workers, k, gain)
                   for k in range(workers) if shares[k] > 0]
        results = [f.result() for f in futures]
    done = [p for p in parts if os.path.exists(p)]
    writer.add_from(done)
    for p in done:
        os.remove(p)
    seconds = max(r["seconds"] for r in results)
    steps = sum(r["steps"] for r in results)
    return {"task": task, "kept": sum(r["kept"] for r in results),
            "failed": sum(r["failed"] for r in results), "steps": steps,
            "seconds": seconds, "steps_per_s": round(steps / max(seconds, 1e-9), 2)}


def run(args: argparse.Namespace) -> int:
    return record(dataclass_from_args(RecordConfig, args))


def record(args: RecordConfig) -> int:
    """Record every task of ``args``; 0 when each got all its episodes."""
    tasks = ["lift", "stack", "pickplacecan"] if args.task == "all" else [args.task]
    max_attempts = args.max_attempts or 2 * args.episodes + 10
    compression = None if args.compression == "none" else args.compression
    from sim_client.envs import TASKS, env_args

    split = "{task}" in args.out
    results = []
    writer = None
    try:
        for task in tasks:
            if writer is None or split:
                if writer is not None:
                    writer.close()
                out = args.out.format(task=task) if split else args.out
                meta = {**env_args([task] if split else tasks, args.image_size),
                        "expert_gain": args.gain}
                writer = DemoWriter(out, meta, compression=compression).__enter__()
            if args.workers == 1:
                r = record_task(task, writer, args.episodes, args.image_size, args.seed_base,
                                max_attempts, gain=args.gain)
            else:
                r = record_parallel(task, writer, args.workers, args.episodes,
                                    args.image_size, args.seed_base, max_attempts, compression,
                                    args.gain)
            results.append(r)
            print(f"{task}: kept {r['kept']} demos, {r['failed']} failed episodes, "
                  f"{r['steps']} steps in {r['seconds']} s ({r['steps_per_s']} steps/s)"
                  f" -> {writer.path}  [{TASKS[task].env_name}]", flush=True)
    finally:
        if writer is not None:
            writer.close()
    return 0 if all(r["kept"] == args.episodes for r in results) else 1
