"""`sparc export policy`: put a trained checkpoint and its measured success into the zoo.

    sparc export policy --checkpoint runs/policy --eval runs/policy/eval.json \\
        --out server/zoo/default_policy

writes ``default_policy.safetensors`` and ``default_policy.json``: the manifest is
the loader's sidecar (config, normalization, weights hash) plus what the
training run and ``sparc eval`` recorded — data files, demo seeds, steps, wall
time, the success table. Nothing in it is typed by hand: the eval report is
refused unless it was measured on exactly these weights, with the Euler steps
the manifest ships (``--flow-steps`` changes them; a shipped manifest given as
``--checkpoint`` keeps its training record).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import pathlib
from typing import Any

from server.policy.base import CheckpointError
from server.policy.checkpoint import load_policy, read_sidecar, resolve, save_policy

log = logging.getLogger(__name__)

MAX_BYTES = 20 * 1024 * 1024


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=pathlib.Path, required=True,
                        help="checkpoint file or run directory (its latest checkpoint)")
    parser.add_argument("--eval", type=pathlib.Path, action="append", default=[],
                        help="`sparc eval --json` report(s) of these weights (repeatable)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path(
        "server/zoo/default_policy"), help="output stem (.safetensors and .json are added)")
    parser.add_argument("--note", action="append", default=[],
                        help="a line of free text for the manifest (repeatable)")
    parser.add_argument("--flow-steps", type=int, default=None,
                        help="Euler steps the shipped policy samples with (default: the "
                             "checkpoint's); every --eval report must have used them")


def _evaluation(report: dict[str, Any], source: pathlib.Path) -> dict[str, Any]:
    tasks = {
        task: {k: r[k] for k in ("successes", "episodes", "success_rate", "wilson95", "seeds",
                                 "max_steps", "mean_steps_success", "wall_s")}
        for task, r in report["tasks"].items()
    }
    return {"report": str(source), "codec": report.get("codec"), "seed": report["seed"],
            "episodes_per_task": report["episodes_per_task"], "execute": report["execute"],
            "lockstep": report.get("lockstep", True), "argv": report.get("argv"),
            "wall_s": report.get("wall_s"), "tasks": tasks}


def manifest_extras(checkpoint: pathlib.Path, reports: list[pathlib.Path],
                    weights_hash: str, notes: list[str],
                    flow_steps: int | None = None) -> dict[str, Any]:
    """The manifest beside the loader's sidecar. ``flow_steps``: the Euler steps shipped;
    a report that records none was measured with the checkpoint's."""
    record = read_sidecar(checkpoint)
    checkpoint_steps = record.get("config", {}).get("flow_steps")
    evaluations = []
    for path in reports:
        report = json.loads(path.read_text())
        if report.get("weights_hash") != weights_hash:
            raise CheckpointError(f"{path} was measured on weights {report.get('weights_hash')!r}"
                                  f", not this checkpoint's {weights_hash!r}")
        measured = report.get("flow_steps") or checkpoint_steps
        if flow_steps is not None and measured != flow_steps:
            raise CheckpointError(f"{path} was measured with {measured} Euler steps, the "
                                  f"manifest ships {flow_steps}")
        evaluations.append(_evaluation(report, path))
    if "training" in record:  # a shipped manifest: its training record goes on
        training, source = record["training"], record.get("source_checkpoint", str(checkpoint))
    else:
        train = record.get("train", {})
        training = {k: train.get(k) for k in ("step", "total_steps", "wall_s", "loss", "torch",
                                              "threads", "args")}
        source = str(checkpoint)
    return {
        "source_checkpoint": source,
        "training": training,
        "data": record.get("data"),
        "evaluation": evaluations,
        "notes": notes,
    }


def run(args: argparse.Namespace) -> int:
    checkpoint = resolve(args.checkpoint)
    policy = load_policy(checkpoint)
    if args.flow_steps is not None:
        try:
            config = dataclasses.replace(policy.config, flow_steps=args.flow_steps)
            config.validate()
        except ValueError as e:
            raise CheckpointError(f"--flow-steps {args.flow_steps}: {e}") from e
        policy.config = config
    extras = manifest_extras(checkpoint, args.eval, policy.weights_hash, args.note,
                             args.flow_steps)
    out = args.out.with_suffix(".safetensors") if args.out.suffix != ".safetensors" else args.out
    path = save_policy(policy, out, extras)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise CheckpointError(f"{path} is {size / 2**20:.1f} MiB, over the zoo's 20 MiB")
    print(f"exported {checkpoint} -> {path} ({size / 2**20:.1f} MiB, weights "
          f"{policy.weights_hash[:12]}) and {path.with_suffix('.json')}")
    return 0
