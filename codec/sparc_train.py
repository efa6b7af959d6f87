"""SPARC's two training phases on top of a frozen backbone (paper §4.2).

``warmup``: the synthesis transform g_s alone, masking off, on the policy's own
action loss over the decoded frames of all cameras. ``joint``: g_s and the mask
selector together on action loss + λ · Σ_cameras tilted rate (eq. 5), with
straight-through Gumbel masks, the robot state through FiLM and the selector's
memory built from the frame the stream sent before (``spacing`` control steps
earlier: one observation per executed chunk), or empty (a refresh frame).

The policy is any object with the ``Policy`` interface's ``action_loss``,
``tokenize``, ``cameras`` and ``chunk_size`` (this package does not import the
server's); it stays frozen and in eval mode. Everything the frozen encoder side
computes comes from :mod:`codec.latent_cache`, so a step costs selector +
synthesis + policy. Checkpoints are safetensors and resume exactly where they
stopped (the batch of step k is drawn from a generator seeded by (seed, k)).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file

from codec.latent_cache import LatentCache
from codec.losses import multi_camera_tilted_rate
from codec.selector import hard_mask
from codec.sparc import SPARC, SparcConfig
from codec.train import _load_checkpoint, cosine_lr, run_checkpointed
from codec.zoo import LoadedModel
from codec.zoo import save as save_zoo
from sparc_stream.config import ConfigError
from sparc_stream.dataset import chunk_steps

log = logging.getLogger(__name__)

STAGES = ("warmup", "joint")


@dataclass
class SparcTrainConfig:
    data: list[str] = field(default_factory=list, metadata={
        "help": "training demo files (the policy's own demos), e.g. data/demos_*.hdf5"})
    val_data: list[str] = field(default_factory=list, metadata={
        "help": "held-out demo files for the measured figures (seeds no training saw)"})
    backbone: str = field(default="hyperprior", metadata={
        "help": "zoo name or .safetensors of the frozen backbone"})
    policy: str = field(default="", metadata={
        "help": "policy checkpoint whose action loss trains the codec (default: shipped)"})
    out: str = field(default="runs/sparc", metadata={"help": "run directory"})
    init: str = field(default="", metadata={
        "help": "joint: start the decoder from this warm-up run directory"})
    steps: int = field(default=600, metadata={"help": "optimizer steps of this stage"})
    batch: int = field(default=12, metadata={"help": "observations (all cameras) per step"})
    lr: float = field(default=1e-4, metadata={"help": "peak learning rate of the decoder"})
    selector_lr: float = field(default=1e-3, metadata={
        "help": "joint: peak learning rate of the mask selector (it starts keeping every entry "
                "and must move its logits by ~2 to drop one within a CPU-sized run)"})
    min_lr: float = field(default=1e-6, metadata={"help": "cosine floor"})
    lmbda: float = field(default=0.1, metadata={"help": "joint: weight of the tilted rate"})
    alpha: float = field(default=0.4, metadata={"help": "joint: tilt alpha of eq. 5"})
    spacing: int = field(default=8, metadata={
        "help": "control steps between frames the stream sends (one per executed chunk)"})
    refresh_prob: float = field(default=0.2, metadata={
        "help": "joint: share of samples coded as refresh frames (empty memory)"})
    stride: int = field(default=2, metadata={"help": "cache every k-th step of a demo"})
    no_memory: bool = field(default=False, metadata={
        "help": "ablation: the selector never sees the previous frame"})
    no_state: bool = field(default=False, metadata={
        "help": "ablation: the selector's FiLM gets a zero robot state"})
    distill: float = field(default=0.0, metadata={
        "help": "weight of a feature-matching term beside the action loss: the frozen "
                "policy's camera features of the decoded frame against those of the raw "
                "frame (cached), normalized by their mean square; 0: the paper's loss"})
    val_rows: int = field(default=240, metadata={"help": "held-out observations evaluated"})
    checkpoint_every: int = field(default=100, metadata={"help": "steps between checkpoints"})
    cache_dir: str = field(default="runs/cache", metadata={"help": "latent caches live here"})
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    seed: int = field(default=0, metadata={"help": "seed of batches, noise and masks"})
    resume: bool = field(default=False, metadata={"help": "continue from out/last.*"})
    ship: str = field(default="", metadata={"help": "write the final model to this zoo path"})

    def validate(self, stage: str | None = None) -> None:
        if stage is not None and stage not in STAGES:
            raise ConfigError(f"stage {stage!r} is not one of {STAGES}")
        if not self.data:
            raise ConfigError("--data: give the demo files the policy was trained on")
        for name in ("steps", "batch", "spacing", "stride", "val_rows", "checkpoint_every"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be positive")
        if self.spacing % self.stride:
            raise ConfigError(f"--spacing {self.spacing} must be a multiple of --stride "
                              f"{self.stride} (the previous frame must be cached)")
        if self.distill < 0:
            raise ConfigError("--distill must be >= 0")
        if not 0.0 <= self.alpha <= 1.0 or self.lmbda < 0 or not 0 <= self.refresh_prob <= 1:
            raise ConfigError("need 0 <= alpha <= 1, lmbda >= 0, 0 <= refresh_prob <= 1")


def lr_at(cfg: SparcTrainConfig, step: int, peak: float) -> float:
    """Linear warm-up over 50 steps, then cosine from ``peak`` to ``min_lr``."""
    return cosine_lr(step, cfg.steps, peak, cfg.min_lr, warmup=50)


class SparcTrainer:
    def __init__(self, cfg: SparcTrainConfig, stage: str, base: LoadedModel, policy: Any,
                 train: LatentCache, val: LatentCache,
                 teacher: dict[int, torch.Tensor] | None = None):
        """``teacher``: per cache (by id), the policy's camera features of the raw frames
        (R, K, tokens, d), needed when ``cfg.distill`` > 0."""
        cfg.validate(stage)
        if cfg.distill > 0 and not teacher:
            raise ConfigError("--distill needs the raw frames' policy features")
        self.teacher = teacher or {}
        self.teacher_scale = {i: float(t.float().pow(2).mean()) for i, t in self.teacher.items()}
        if tuple(policy.cameras) != train.cameras:
            raise ConfigError(f"the policy reads {list(policy.cameras)}, the frames hold "
                              f"{list(train.cameras)}")
        if base.model.cfg.use_selector:
            log.info("backbone %s carries a selector: only its backbone is used", base.model_id)
        self.cfg, self.stage, self.base, self.policy = cfg, stage, base, policy
        self.train_data, self.val_data = train, val
        self.out = pathlib.Path(cfg.out)
        mcfg = SparcConfig(**{**base.model.cfg.to_dict(), "use_selector": stage == "joint"})
        torch.manual_seed(cfg.seed)
        self.model = SPARC(mcfg)
        self.model.backbone.load_state_dict(base.model.backbone.state_dict())
        self.warmup_from = self._load_warmup(cfg.init) if cfg.init else None
        for p in self.model.parameters():
            p.requires_grad_(False)
        groups = [{"params": list(self.model.backbone.g_s.parameters()), "peak": cfg.lr}]
        if self.model.selector is not None:
            groups.append({"params": list(self.model.selector.parameters()),
                           "peak": cfg.selector_lr})
        for g in groups:
            for p in g["params"]:
                p.requires_grad_(True)
        self.opt = torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=0.0)
        for p in policy.parameters():
            p.requires_grad_(False)
        policy.eval()
        self.ids = {id(c): policy.tokenize(c.instructions) for c in (train, val)}
        self.partners = {id(c): c.partner_rows(cfg.spacing) for c in (train, val)}
        self.weights = train.task_weights()
        self.step, self.history, self.wall_s = 0, [], 0.0
        if cfg.resume and (self.out / "last.safetensors").exists():
            self.step, self.history = _load_checkpoint(self.out, self.model, self.opt)
            self.wall_s = self.history[-1].get("wall_s", 0.0) if self.history else 0.0
            log.info("resumed %s at step %d", self.out, self.step)
        elif (self.out / "last.safetensors").exists():
            raise ConfigError(f"{self.out} holds a run; pass --resume or choose another --out")
        rng = np.random.default_rng(cfg.seed)
        self.val_index = rng.permutation(len(val))[: cfg.val_rows]

    def _load_warmup(self, run: str) -> dict:
        path = pathlib.Path(run)
        weights = path / "last.safetensors" if path.is_dir() else path
        if not weights.exists():
            raise ConfigError(f"--init {run}: no warm-up checkpoint {weights}")
        state = load_file(str(weights))
        g_s = {k[len("backbone.g_s."):]: v for k, v in state.items()
               if k.startswith("backbone.g_s.")}
        if not g_s:
            raise ConfigError(f"--init {run}: {weights} holds no synthesis transform")
        self.model.backbone.g_s.load_state_dict(g_s)
        meta_path = weights.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        log.info("decoder from the warm-up %s (step %s)", weights, meta.get("step"))
        return {"path": str(weights), "steps": meta.get("step")}

    # ---- one batch ------------------------------------------------------------------
    def forward(self, data: LatentCache, rows: np.ndarray, gen: torch.Generator,
                training: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        """Decode the rows' frames of every camera, score them with the policy."""
        cfg, b = self.cfg, len(rows)
        k = len(data.cameras)
        y_hat = data.y_hat[rows].float()  # (B, K, M, h, w)
        bits = data.bits[rows].float()
        state = torch.from_numpy(data.state[data.row_step[rows]])
        if self.model.selector is None:
            m = torch.ones_like(y_hat)
        else:
            u = data.u[rows].float()
            prev_rows = self.partners[id(data)][rows]
            refresh = torch.from_numpy(prev_rows < 0)
            if training and cfg.refresh_prob > 0:
                refresh |= torch.rand(b, generator=gen) < cfg.refresh_prob
            if cfg.no_memory:
                refresh[:] = True
            u_prev = data.u[np.maximum(prev_rows, 0)].float()
            u_prev = torch.where(refresh[:, None, None, None, None], u, u_prev)
            memory = torch.stack([u_prev, u], dim=2).flatten(0, 1)  # (B*K, 2, U, h, w)
            film = torch.zeros_like(state) if cfg.no_state else state
            logits = self.model.selector(memory, film.repeat_interleave(k, 0),
                                         torch.arange(k).repeat(b))
            m = (self.model.selector.gumbel_mask(logits, gen) if training
                 else hard_mask(logits)).view_as(y_hat)
        x_hat = self.model.backbone.g_s((y_hat * m).flatten(0, 1)).clamp(0.0, 1.0)
        steps, valid = chunk_steps(data.row_step[rows], data.episode_end,
                                   self.policy.chunk_size)
        batch = {
            "images": x_hat.view(b, k, *x_hat.shape[1:]),
            "state": state,
            "instruction_ids": self.ids[id(data)][torch.from_numpy(
                data.episode[data.row_step[rows]])],
            "actions": torch.from_numpy(data.actions[steps]),
            "action_mask": torch.from_numpy(valid),
        }
        action = self.policy.action_loss(batch, generator=gen)
        loss = action
        distill = torch.zeros(())
        if cfg.distill > 0:
            feats = self.policy.camera_features(batch["images"])
            target = self.teacher[id(data)][rows].float()
            distill = (feats - target).pow(2).mean() / self.teacher_scale[id(data)]
            loss = loss + cfg.distill * distill
        rate = torch.zeros(())
        if self.model.selector is not None:
            rate = multi_camera_tilted_rate([bits[:, i] for i in range(k)],
                                            [m[:, i] for i in range(k)], cfg.alpha).mean()
            loss = loss + cfg.lmbda * rate
        pixels = data.image_size ** 2
        with torch.no_grad():
            y_bits = (m * bits).flatten(2).sum(2)  # (B, K)
            stats = {
                "loss": loss.item(), "action_loss": action.item(), "tilted_rate": rate.item(),
                "distill": distill.item(),
                "bpp": ((y_bits + data.z_bits[rows]) / pixels).mean(0).tolist(),
                "mask_ratio": (1.0 - m.flatten(2).mean(2)).mean(0).tolist(),
            }
        return loss, stats

    # ---- loops ----------------------------------------------------------------------
    def train_step(self) -> dict[str, Any]:
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, self.step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        rows = rng.choice(len(self.train_data), size=cfg.batch, p=self.weights)
        for g in self.opt.param_groups:
            g["lr"] = lr_at(cfg, self.step, g["peak"])
        self.model.train()
        loss, stats = self.forward(self.train_data, rows, gen, training=True)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for g in self.opt.param_groups for p in g["params"]]
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        self.opt.step()
        self.step += 1
        return stats

    @torch.no_grad()
    def evaluate(self) -> dict[str, Any]:
        """Held-out figures with fixed rows and noise: threshold masks, no refresh draw."""
        self.model.eval()
        totals: dict[str, Any] = {}
        chunks = np.array_split(self.val_index, max(1, len(self.val_index) // 24))
        for i, rows in enumerate(chunks):
            gen = torch.Generator().manual_seed(10_000 + i)
            _, stats = self.forward(self.val_data, rows, gen, training=False)
            for key, value in stats.items():
                totals.setdefault(key, []).append(np.asarray(value) * len(rows))
        n = sum(len(r) for r in chunks)
        out = {k: (np.sum(v, axis=0) / n).tolist() for k, v in totals.items()}
        out["bpp_total"] = float(np.sum(out["bpp"]) / len(out["bpp"]))
        return out

    def run(self, until: int | None = None) -> dict[str, Any]:
        """Train to ``cfg.steps`` (or stop at ``until``, checkpointed, to resume later)."""
        last = run_checkpointed(self, until, f"train sparc {self.stage}", lambda s: {
            "act": f"{s['action_loss']:.4f}", "bpp": "/".join(f"{v:.3f}" for v in s["bpp"]),
            "mask": "/".join(f"{v:.2f}" for v in s["mask_ratio"])})
        log.info("step %d: %s", self.step, _brief(last["val"]))
        return last

    def trained_module(self) -> torch.nn.Module:
        return self.model

    def ship(self, path: pathlib.Path, data_key: str) -> str:
        cfg, final = self.cfg, self.history[-1]
        base_id = self.base.model_id
        if self.stage == "warmup":
            model_id = f"{base_id}-warm{self.step}"
        else:
            warm = (self.warmup_from or {}).get("steps") or 0
            model_id = (base_id.replace("hyperprior", "sparc", 1)
                        + f"-w{warm}-l{cfg.lmbda:g}-a{cfg.alpha:g}-s{self.step}")
        self.model.eval()
        self.model.update()
        manifest = {
            "model_id": model_id, "trained": True, "stage": f"sparc {self.stage}",
            "selector_trained": self.stage == "joint",
            "backbone": {"model_id": base_id, "weights_hash": self.base.weights_hash},
            "policy": {"model_id": self.policy.model_id,
                       "weights_hash": self.policy.weights_hash},
            "warmup": self.warmup_from,
            "how": {"command": f"sparc train codec --stage {self.stage}",
                    **dataclasses.asdict(cfg)},
            "data_key": data_key,
            "steps": self.step, "wall_s": round(self.wall_s, 1),
            "held_out": {"before": self.history[0]["val"], "after": final["val"],
                         "cameras": list(self.train_data.cameras),
                         "rows": int(len(self.val_index))},
        }
        return save_zoo(self.model, pathlib.Path(path), manifest)


def _brief(val: dict[str, Any]) -> str:
    return (f"action loss {val['action_loss']:.4f}, bpp "
            + "/".join(f"{v:.3f}" for v in val["bpp"])
            + ", mask " + "/".join(f"{v:.2f}" for v in val["mask_ratio"]))
