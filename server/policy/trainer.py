"""Behaviour-cloning loop of the flow policy: AdamW, warm-up + cosine LR, grad clip,
an EMA of the weights (the EMA is what gets served), periodic resumable checkpoints.

Every step draws its batch, augmentation and flow noise from generators seeded
by ``(seed, step)``, so a run resumed from a checkpoint continues exactly as the
uninterrupted run would have (the tests check this bit for bit).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from server.policy.base import CheckpointError
from server.policy.checkpoint import (
    checkpoints,
    read_sidecar,
    save_policy,
    train_state_path,
)
from server.policy.data import ChunkData, make_batch, make_correction_batch, normalization_stats
from server.policy.flow import FlowPolicy, FlowPolicyConfig
from server.policy.tokenizer import build_vocab

log = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    data: list[str] = field(default_factory=list, metadata={
        "help": "demonstration HDF5 files (robomimic layout), e.g. data/demos_*.hdf5"})
    out: str = field(default="runs/policy", metadata={"help": "run directory for checkpoints"})
    steps: int = field(default=10000, metadata={"help": "total optimizer steps"})
    batch: int = field(default=32, metadata={"help": "batch size"})
    lr: float = field(default=3e-4, metadata={"help": "peak learning rate"})
    min_lr_ratio: float = field(default=0.05, metadata={"help": "final LR / peak LR (cosine)"})
    warmup: int = field(default=300, metadata={"help": "linear warm-up steps"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay"})
    grad_clip: float = field(default=1.0, metadata={"help": "gradient-norm clip"})
    ema: float = field(default=0.999, metadata={"help": "EMA decay of served weights (0: off)"})
    seed: int = field(default=0, metadata={"help": "seed of init, batches and noise"})
    threads: int = field(default=0, metadata={"help": "torch.set_num_threads (0: leave as is)"})
    checkpoint_every: int = field(default=1000, metadata={"help": "checkpoint every N steps"})
    checkpoint_minutes: float = field(default=5.0, metadata={
        "help": "also checkpoint when this many minutes passed since the last one (0: off)"})
    keep: int = field(default=2, metadata={"help": "checkpoints kept (older ones deleted; 0: all)"})
    log_every: int = field(default=50, metadata={"help": "steps between log lines"})
    resume: bool = field(default=False, metadata={"help": "continue from the latest checkpoint"})
    balance_tasks: bool = field(default=True, metadata={
        "help": "draw every task equally often (else every frame: long tasks dominate)"})
    max_demos: int = field(default=0, metadata={"help": "demos read per file (0: all)"})
    # Defaults are the shipped policy's: sized so a CPU run reaches a few thousand steps
    # in an hour on a shared 2-core machine (see server/zoo/default_policy.json).
    d_model: int = field(default=192, metadata={"help": "transformer width"})
    n_layers: int = field(default=4, metadata={"help": "transformer layers"})
    n_heads: int = field(default=6, metadata={"help": "attention heads"})
    input_size: int = field(default=64, metadata={"help": "image side inside the policy"})
    chunk_size: int = field(default=16, metadata={"help": "actions per chunk"})
    flow_steps: int = field(default=10, metadata={"help": "Euler steps at inference"})
    shift_pad: int = field(default=4, metadata={"help": "random-shift augmentation pixels"})
    cnn_channels: tuple[int, ...] = field(default=(16, 32, 64, 128), metadata={
        "help": "conv widths of the camera CNN"})
    cnn_strides: tuple[int, ...] = field(default=(2, 2, 2, 1), metadata={
        "help": "conv strides of the camera CNN (one per width)"})
    pool: int = field(default=2, metadata={"help": "CNN output pooled to pool x pool tokens"})
    keypoints: int = field(default=32, metadata={
        "help": "spatial-softmax keypoints per camera, as one more token (0: none)"})
    max_delay: int = field(default=0, metadata={
        "help": "train the committed-prefix conditioning of real-time chunking for delays "
                "0..D control steps (0: a lockstep-only policy)"})
    corrections: list[str] = field(default_factory=list, metadata={
        "help": "`sparc corrections` files for the demos in --data: chunks that finish "
                "what a committed prefix left undone (needs --max-delay)"})
    corrections_share: float = field(default=0.5, metadata={
        "help": "fraction of each batch drawn from --corrections"})
    init: str = field(default="", metadata={
        "help": "start from this policy checkpoint's weights (architecture and normalization "
                "from it; --max-delay may add delay conditioning) instead of random"})

    def validate(self) -> None:
        for name in ("steps", "batch", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, "
                                 f"got {getattr(self, name)}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"--ema must be in [0, 1), got {self.ema}")
        if not 0.0 <= self.corrections_share <= 1.0:
            raise ValueError(f"--corrections-share must be in [0, 1], got "
                             f"{self.corrections_share}")
        if self.lr <= 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"bad learning rate {self.lr} / min ratio {self.min_lr_ratio}")

    def policy_config(self, vocab: tuple[str, ...], cameras: tuple[str, ...],
                      image_size: int) -> FlowPolicyConfig:
        return FlowPolicyConfig(
            cameras=cameras, image_size=image_size, input_size=self.input_size,
            chunk_size=self.chunk_size, d_model=self.d_model, n_layers=self.n_layers,
            n_heads=self.n_heads, flow_steps=self.flow_steps, shift_pad=self.shift_pad,
            cnn_channels=tuple(self.cnn_channels), cnn_strides=tuple(self.cnn_strides),
            pool=self.pool, keypoints=self.keypoints, vocab=vocab, max_delay=self.max_delay,
        )


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up to ``lr``, then cosine down to ``lr * min_lr_ratio`` at ``steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(
        math.pi * progress)))


def _balanced(task_of_sample: np.ndarray) -> np.ndarray:
    _, inverse, counts = np.unique(task_of_sample, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    return w / w.sum()


def frame_weights(data: ChunkData) -> np.ndarray:
    """Sampling probability per frame such that each task gets the same share.

    Lift demos are ~40 steps and PickPlaceCan ~140: drawn by frame, Lift would get a
    sixth of the batches although it has as many demonstrations as the others.
    """
    w = _balanced(np.asarray(data.tasks)[data.episode[:data.demo_frames]])
    return np.concatenate([w, np.zeros(len(data) - len(w))])


def correction_weights(data: ChunkData) -> np.ndarray:
    """Sampling probability per correction sample, each task the same share."""
    return _balanced(np.asarray(data.tasks)[data.episode[data.corrections.frame]])


def _optimizer(policy: FlowPolicy, cfg: TrainConfig) -> torch.optim.AdamW:
    return torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """Optimizer state as safetensors-ready tensors plus JSON-ready param groups."""
    sd = opt.state_dict()
    tensors = {f"optim.{i}.{k}": torch.as_tensor(v) for i, st in sd["state"].items()
               for k, v in st.items()}
    groups = [{k: list(v) if isinstance(v, tuple) else v for k, v in g.items()}
              for g in sd["param_groups"]]
    return tensors, groups


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], groups: list) -> dict[str, Any]:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, t in tensors.items():
        if name.startswith("optim."):
            _, i, key = name.split(".", 2)
            state.setdefault(int(i), {})[key] = t
    groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()} for g in groups]
    return {"state": state, "param_groups": groups}


def _init_from(cfg: TrainConfig, data: ChunkData, cameras: tuple[str, ...],
               image_size: int) -> FlowPolicy:
    """A policy with ``cfg.init``'s architecture, weights and normalization, and
    ``cfg.max_delay``: delay conditioning needs no new weights (per-token flow times go
    through the same time embedding), so a lockstep policy can be fine-tuned into one."""
    from server.policy.checkpoint import load_policy

    start = load_policy(cfg.init)
    pcfg = dataclasses.replace(start.config, max_delay=cfg.max_delay)
    pcfg.validate()
    if tuple(pcfg.cameras) != tuple(cameras) or pcfg.image_size != image_size:
        raise CheckpointError(f"--init {cfg.init} reads cameras {list(pcfg.cameras)} at "
                              f"{pcfg.image_size}²; the data has {list(cameras)} at "
                              f"{image_size}²")
    unknown = sorted(set(build_vocab(data.instructions)) - set(pcfg.vocab))
    if unknown:
        log.warning("--init %s has no tokens for %s: they read as <unk>", cfg.init, unknown)
    policy = FlowPolicy(pcfg)
    policy.load_state_dict(start.state_dict())
    log.info("initialised from %s (weights %s), max_delay %d", cfg.init,
             start.weights_hash[:12], cfg.max_delay)
    return policy


class Trainer:
    """Owns the policy, its EMA and optimizer; ``run`` trains up to ``cfg.steps``."""

    def __init__(self, cfg: TrainConfig, data: ChunkData, cameras: tuple[str, ...],
                 image_size: int, data_info: dict[str, Any] | None = None):
        cfg.validate()
        self.cfg, self.data, self.out = cfg, data, pathlib.Path(cfg.out)
        self.data_info = data_info or {"summary": data.summary()}
        self.step, self.wall_s = 0, 0.0
        existing = checkpoints(self.out)
        if cfg.resume and existing:
            self._resume(existing[-1][1])
        else:
            if existing:
                raise CheckpointError(f"{self.out} already holds checkpoints; pass --resume "
                                      f"to continue or choose another --out")
            torch.manual_seed(cfg.seed)
            if cfg.init:
                self.policy = _init_from(cfg, data, cameras, image_size)
            else:
                pcfg = cfg.policy_config(build_vocab(data.instructions), cameras, image_size)
                self.policy = FlowPolicy(pcfg)
                self.policy.set_normalization(**{k: torch.from_numpy(v) for k, v in
                                                 normalization_stats(data).items()})
            self.opt = _optimizer(self.policy, cfg)
            self.ema = {k: v.detach().clone() for k, v in self.policy.state_dict().items()}
        self.instruction_ids = self.policy.tokenizer(data.instructions)
        self.frame_weights = frame_weights(data) if cfg.balance_tasks else None
        self.n_corrections = 0
        if data.corrections is not None and cfg.corrections_share > 0:
            longest = int(data.corrections.delay.max())
            if longest > self.policy.max_delay:
                raise ValueError(f"corrections commit up to {longest} actions but the policy "
                                 f"conditions on {self.policy.max_delay}: pass --max-delay "
                                 f"{longest} or more")
            self.n_corrections = max(1, round(cfg.batch * cfg.corrections_share))
            self.correction_weights = correction_weights(data)

    def _resume(self, path: pathlib.Path) -> None:
        from safetensors.torch import load_file

        record = read_sidecar(path)
        train = record.get("train", {})
        self.policy = FlowPolicy(FlowPolicyConfig.from_dict(record["config"]))
        if not train_state_path(path).exists():
            raise CheckpointError(f"{path}: no {train_state_path(path).name} to resume from")
        state = load_file(str(train_state_path(path)))
        self.policy.load_state_dict({k[6:]: v for k, v in state.items()
                                     if k.startswith("model.")})
        self.ema = load_file(str(path))
        self.opt = _optimizer(self.policy, self.cfg)
        self.opt.load_state_dict(_unflatten_optimizer(state, train["optimizer"]))
        self.step, self.wall_s = int(train["step"]), float(train.get("wall_s", 0.0))
        if train.get("total_steps") != self.cfg.steps:
            log.warning("resuming a run planned for %s steps with --steps %s: the LR "
                        "schedule changes from here", train.get("total_steps"), self.cfg.steps)
        asked = self.cfg.policy_config(self.policy.config.vocab, self.policy.cameras,
                                       self.policy.image_size)
        if asked != self.policy.config:
            log.warning("resuming: the architecture comes from the checkpoint (%s); model "
                        "flags given now are ignored", self.policy.config)
        unknown = sorted({w for w in self.data.instructions} - set(record.get(
            "data", {}).get("instructions", self.data.instructions)))
        if unknown:
            log.warning("resumed run sees instructions it was not started with: %s", unknown)
        log.info("resumed %s at step %d (%.0f s of training so far)", path, self.step,
                 self.wall_s)

    def train_step(self, step: int) -> tuple[float, float]:
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        if self.frame_weights is None:
            index = rng.integers(0, self.data.demo_frames or len(self.data), size=cfg.batch)
        else:
            index = rng.choice(len(self.data), size=cfg.batch, p=self.frame_weights)
        batch = make_batch(self.data, index[:cfg.batch - self.n_corrections],
                           self.policy.chunk_size, self.instruction_ids)
        if self.n_corrections:
            batch["delay"] = self.policy.sample_delay(len(batch["state"]), gen)
            picked = rng.choice(len(self.data.corrections), size=self.n_corrections,
                                p=self.correction_weights)
            extra = make_correction_batch(self.data, picked, self.instruction_ids)
            batch = {k: torch.cat([batch[k], extra[k].to(batch[k].dtype)]) for k in batch}
        for g in self.opt.param_groups:
            g["lr"] = lr_at(cfg, step)
        self.policy.train()
        loss = self.policy.action_loss(batch, generator=gen)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
        self.opt.step()
        self._update_ema(step)
        return loss.item(), grad_norm.item()

    @torch.no_grad()
    def _update_ema(self, step: int) -> None:
        # Warm-up of the decay (as in Diffusion Policy) so early weights fade fast.
        decay = min(self.cfg.ema, (1 + step) / (10 + step))
        for name, value in self.policy.state_dict().items():
            if value.is_floating_point() and self.cfg.ema > 0:
                self.ema[name].mul_(decay).add_(value, alpha=1 - decay)
            else:
                self.ema[name].copy_(value)

    def save(self, loss: float | None) -> pathlib.Path:
        serving = FlowPolicy(self.policy.config)
        serving.load_state_dict(self.ema)
        optim_tensors, groups = _flatten_optimizer(self.opt)
        train_state = {f"model.{k}": v for k, v in self.policy.state_dict().items()}
        train_state.update(optim_tensors)
        extra = {
            "train": {"step": self.step, "total_steps": self.cfg.steps, "wall_s": self.wall_s,
                      "loss": loss, "optimizer": groups, "torch": torch.__version__,
                      "threads": torch.get_num_threads(),
                      "args": dataclasses.asdict(self.cfg)},
            "data": {**self.data_info, "instructions": sorted(set(self.data.instructions))},
        }
        path = save_policy(serving, self.out / f"ckpt_{self.step:07d}.safetensors", extra,
                           train_state)
        self._prune()
        log.info("checkpoint %s (step %d, loss %s)", path, self.step, loss)
        return path

    def _prune(self) -> None:
        if self.cfg.keep <= 0:
            return
        for _, path in checkpoints(self.out)[: -self.cfg.keep]:
            for p in (path.with_suffix(".json"), path, train_state_path(path)):
                p.unlink(missing_ok=True)

    def run(self, progress: Callable[[int], Any] | None = None) -> pathlib.Path:
        """Train to ``cfg.steps``; returns the last checkpoint. ``progress`` wraps the range."""
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        log_file = (self.out / "train_log.jsonl").open("a")
        steps = range(self.step, cfg.steps)
        bar = progress(steps) if progress else steps
        last_save, window, loss_avg = time.monotonic(), [], None
        t_start, wall_start = time.monotonic(), self.wall_s
        try:
            for step in bar:
                loss, grad_norm = self.train_step(step)
                self.step = step + 1
                self.wall_s = wall_start + time.monotonic() - t_start
                window.append(loss)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    loss_avg = float(np.mean(window))
                    window = []
                    row = {"step": self.step, "loss": loss_avg, "grad_norm": grad_norm,
                           "lr": lr_at(cfg, step), "wall_s": round(self.wall_s, 1)}
                    log_file.write(json.dumps(row) + "\n")
                    log_file.flush()
                    if hasattr(bar, "set_postfix"):
                        bar.set_postfix(loss=f"{loss_avg:.4f}", lr=f"{row['lr']:.2e}")
                due = self.step % cfg.checkpoint_every == 0 or (
                    cfg.checkpoint_minutes > 0
                    and time.monotonic() - last_save >= 60 * cfg.checkpoint_minutes)
                if due and self.step < cfg.steps:
                    self.save(loss_avg)
                    last_save = time.monotonic()
        finally:
            log_file.close()
        return self.save(loss_avg)
