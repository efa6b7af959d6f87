"""`sparc train policy`: behaviour-clone the default flow policy on recorded demos.

    sparc train policy --data data/demos_*.hdf5 --out runs/policy --steps 8000 --threads 2
    sparc train policy --data data/demos_*.hdf5 --out runs/policy --steps 8000 --resume

Checkpoints (safetensors + JSON sidecar) land in ``--out`` every
``--checkpoint-every`` steps or ``--checkpoint-minutes``; ``--resume`` continues
from the latest one, bit for bit as if never interrupted.
"""

from __future__ import annotations

import argparse
import logging
import pathlib

import torch
from tqdm import tqdm

from server.policy.base import PolicyInputError
from server.policy.data import build_chunk_data, load_corrections
from server.policy.trainer import TrainConfig, Trainer
from sparc_stream.config import add_dataclass_arguments, dataclass_from_args, expand_patterns
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, TrainConfig)


def _files(patterns: list[str]) -> list[pathlib.Path]:
    files = expand_patterns(patterns)
    missing = [str(f) for f in files if not f.exists()]
    if not files or missing:
        raise PolicyInputError(f"no demonstration files {missing or patterns}")
    return files


def load_demos(files: list[pathlib.Path], max_demos: int):
    """Yield (file, demo) file by file, so only one file's full-size frames sit in memory."""
    from sparc_stream.dataset import iter_demos

    for path in files:
        for i, demo in enumerate(iter_demos(path, cameras=CAMERAS)):
            if max_demos and i >= max_demos:
                break
            yield path, demo


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(TrainConfig, args)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    files = _files(cfg.data)
    sizes: set[int] = set()
    seeds: dict[str, list[int]] = {}
    keys: list[tuple[str, str]] = []

    def demos():
        for path, demo in load_demos(files, cfg.max_demos):
            keys.append((str(path.resolve()), demo.name))
            sizes.add(int(demo.images[CAMERAS[0]].shape[1]))
            if demo.seed is not None:
                seeds.setdefault(demo.task, []).append(int(demo.seed))
            yield demo

    data = build_chunk_data(demos(), CAMERAS, cfg.input_size)
    if len(sizes) != 1:
        raise PolicyInputError(f"demos mix frame sizes {sorted(sizes)}; train on one size")
    corrections = _files(cfg.corrections) if cfg.corrections else []
    if corrections:
        data.corrections = load_corrections([str(f) for f in corrections], data, keys)
    summary = data.summary()
    log.info("data: %d frames in %d episodes %s", summary["frames"], summary["episodes"],
             summary["per_task"])
    trainer = Trainer(cfg, data, CAMERAS, sizes.pop(),
                      data_info={"files": [str(f) for f in files], "summary": summary,
                                 "corrections": [str(f) for f in corrections],
                                 "seeds": {t: [min(v), max(v), len(v)] for t, v in
                                           seeds.items()}})
    n_params = sum(p.numel() for p in trainer.policy.parameters())
    log.info("policy %s: %.2f M parameters, %d threads, from step %d to %d",
             trainer.policy.model_id, n_params / 1e6, torch.get_num_threads(),
             trainer.step, cfg.steps)
    path = trainer.run(lambda r: tqdm(r, initial=r.start, total=r.stop, desc="train policy",
                                      unit="step", mininterval=5.0, smoothing=0.05))
    print(f"final checkpoint: {path} (step {trainer.step}, {trainer.wall_s:.0f} s)")
    return 0
