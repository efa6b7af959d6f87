"""`sparc experts`: success rate of each scripted expert over fixed seeds, no rendering.

Seeds run from ``--seed-base`` (1000 by default, disjoint from the policy eval seeds
that start at 42). Prints a table and, with ``--json``, writes the same figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field

from tqdm import tqdm

from sparc_stream.config import ConfigError, add_dataclass_arguments, dataclass_from_args

log = logging.getLogger(__name__)

TASKS = ("lift", "stack", "pickplacecan")


@dataclass
class ExpertEvalConfig:
    task: str = field(default="all", metadata={
        "help": "task to measure, or all", "choices": (*TASKS, "all")})
    episodes: int = field(default=50, metadata={"help": "episodes (seeds) per task"})
    seed_base: int = field(default=1000, metadata={"help": "first episode seed"})
    json: str | None = field(default=None, metadata={"help": "write the results to this file"})
    gain: float = field(default=1.0, metadata={
        "help": "scales the expert's position and orientation gains (1: as the shipped demos)"})
    delay: int = field(default=0, metadata={
        "help": "control steps between the state an action is computed from and the step "
                "it is applied at (a real-time robot's feedback delay)"})

    def validate(self) -> None:
        if self.episodes <= 0:
            raise ConfigError(f"episodes must be positive, got {self.episodes}")
        if not self.gain > 0 or self.delay < 0:
            raise ConfigError(f"gain must be positive and delay non-negative, got "
                              f"{self.gain} and {self.delay}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ExpertEvalConfig)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % for z = 1.96)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def evaluate_task(task: str, episodes: int, seed_base: int, gain: float = 1.0,
                  delay: int = 0) -> dict:
    from sim_client.envs import make_env
    from sim_client.experts import Expert, run_episode

    env = make_env(task, render=False, seed=seed_base)
    successes, steps, failed_seeds = 0, [], []
    start = time.perf_counter()
    try:
        for seed in tqdm(range(seed_base, seed_base + episodes), desc=f"expert {task}",
                         unit="ep"):
            ep = run_episode(env, Expert(task, seed, gain), seed, delay=delay)
            steps.append(ep.steps)
            if ep.success:
                successes += 1
            else:
                failed_seeds.append(seed)
    finally:
        env.close()
    seconds = time.perf_counter() - start
    lo, hi = wilson(successes, episodes)
    return {
        "task": task, "episodes": episodes, "successes": successes,
        "success_rate": successes / episodes, "wilson95": [round(lo, 4), round(hi, 4)],
        "mean_steps": sum(steps) / len(steps), "max_steps": max(steps),
        "horizon": env.horizon, "failed_seeds": failed_seeds,
        "seconds": round(seconds, 1), "steps_per_s": round(sum(steps) / seconds, 1),
        "seed_base": seed_base, "gain": gain, "delay": delay,
    }


def format_table(results: list[dict]) -> str:
    lines = [f"{'task':<14}{'success':>10}{'rate':>8}{'wilson 95%':>16}"
             f"{'mean steps':>12}{'max':>6}{'steps/s':>9}"]
    for r in results:
        lo, hi = r["wilson95"]
        lines.append(f"{r['task']:<14}{r['successes']:>5}/{r['episodes']:<4}"
                     f"{r['success_rate']:>8.0%}{f'[{lo:.2f}, {hi:.2f}]':>16}"
                     f"{r['mean_steps']:>12.1f}{r['max_steps']:>6}{r['steps_per_s']:>9.1f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    args = dataclass_from_args(ExpertEvalConfig, args)
    tasks = TASKS if args.task == "all" else (args.task,)
    results = [evaluate_task(t, args.episodes, args.seed_base, args.gain, args.delay)
               for t in tasks]
    print(format_table(results), flush=True)
    if args.json:
        parent = os.path.dirname(os.path.abspath(args.json))
        os.makedirs(parent, exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"results": results}, f, indent=2)
        log.info("wrote %s", args.json)
    return 0
