"""Training the temporal prior (:mod:`codec.temporal`) on the symbols a stream sends.

The backbone is frozen, so every recorded frame has fixed symbols: z's
``round(z - median)`` and y's ``round(y - mu)``. They are computed once per
(backbone, demo files) and cached with the masks each SPARC point's selector
gives the frame (its memory being the frame sent ``spacing`` steps before, as in
deployment); a training step is then the prior's two small networks and the
hyper-synthesis. The loss is the rate alone, in bits per pixel, of frame t's
kept symbols given frame t - spacing: the decoded images do not change.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from tqdm import tqdm

from codec.latent_cache import read_meta, source_key, write_tensors
from codec.selector import hard_mask
from codec.sparc import SPARC
from codec.temporal import TemporalPrior
from codec.train import _load_checkpoint, cosine_lr, run_checkpointed
from codec.zoo import LoadedModel
from sparc_stream.config import ConfigError
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)

CACHE_FORMAT = "sparc-symbol-cache/1"
UNMASKED = "unmasked"


@dataclass
class TemporalTrainConfig:
    data: list[str] = field(default_factory=list, metadata={
        "help": "training demo files, e.g. data/demos_*.hdf5"})
    val_data: list[str] = field(default_factory=list, metadata={
        "help": "held-out demo files for the measured figures"})
    backbone: str = field(default="hyperprior", metadata={
        "help": "zoo name of the frozen backbone the prior codes for"})
    masks_from: list[str] = field(default_factory=list, metadata={
        "help": "SPARC points (same backbone) whose masks the prior trains on (none: the "
                "plain backbone stream, as the perceptual rungs' priors were trained)"})
    unmasked_share: float = field(default=1.0, metadata={
        "help": "share of samples coded with no mask (the plain backbone stream)"})
    out: str = field(default="runs/temporal", metadata={"help": "run directory"})
    steps: int = field(default=3000, metadata={"help": "optimizer steps"})
    batch: int = field(default=16, metadata={"help": "rows per step (x cameras)"})
    lr: float = field(default=1e-3, metadata={"help": "peak learning rate (cosine)"})
    min_lr: float = field(default=1e-5, metadata={"help": "final learning rate"})
    width: int = field(default=192, metadata={"help": "channels of the y head"})
    spacing: int = field(default=8, metadata={
        "help": "control steps between frames the stream sends (one per executed chunk)"})
    stride: int = field(default=2, metadata={"help": "cache every stride-th demo step"})
    val_rows: int = field(default=400, metadata={"help": "held-out rows measured"})
    checkpoint_every: int = field(default=250, metadata={"help": "steps between checkpoints"})
    cache_dir: str = field(default="runs/cache", metadata={"help": "symbol cache directory"})
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    seed: int = field(default=0, metadata={"help": "sampling seed"})
    resume: bool = field(default=False, metadata={"help": "continue the run in --out"})
    ship: str = field(default="", metadata={
        "help": "write the trained prior here (.safetensors) with its manifest"})

    def validate(self) -> None:
        for name in ("steps", "batch", "spacing", "stride", "val_rows", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be positive")
        if self.spacing % self.stride:
            raise ConfigError(f"--spacing {self.spacing} must be a multiple of --stride "
                              f"{self.stride}")
        if not 0.0 <= self.unmasked_share <= 1.0:
            raise ConfigError("--unmasked-share must be in [0, 1]")
        if not self.masks_from and self.unmasked_share < 1.0:
            raise ConfigError("no --masks-from: give SPARC points or --unmasked-share 1")


# ---- the symbol cache ------------------------------------------------------------------
@dataclass
class SymbolCache:
    z: torch.Tensor  # (R, K, N, hz, wz) int8, round(z - median)
    y: torch.Tensor  # (R, K, M, h, w) int16, round(y - mu)
    masks: dict[str, torch.Tensor]  # name -> (R, K, M, h, w) bool, the point's mask
    partner: np.ndarray  # (R,) row sent `spacing` steps earlier, -1 for a refresh
    image_size: int
    meta: dict

    def __len__(self) -> int:
        return len(self.partner)


@torch.no_grad()
def _symbols(bb, frames: np.ndarray):
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    y = bb.g_a(x)
    eb = bb.entropy_bottleneck
    med = eb.medians.view(1, -1, 1, 1)
    zs = torch.round(bb.h_a(y) - med).clamp(-eb.tail, eb.tail)
    means, _, u = bb.hyper_synthesis(zs + med)
    ys = torch.round(y - means).clamp(-bb.gaussian_conditional.tail, bb.gaussian_conditional.tail)
    return zs.to(torch.int8), ys.to(torch.int16), u


@torch.no_grad()
def _masks(model: SPARC, u: torch.Tensor, u_prev: torch.Tensor, state: torch.Tensor,
           camera: int) -> torch.Tensor:
    memory = torch.stack([u_prev, u], dim=1)
    cams = torch.full((len(u),), camera, dtype=torch.long)
    return hard_mask(model.selector(memory, state, cams)).bool()


def build(base: LoadedModel, points: dict[str, LoadedModel], paths: list[str], stride: int,
          spacing: int, batch: int = 64) -> SymbolCache:
    from sparc_stream.dataset import iter_demos

    bb = base.model.backbone
    bb.eval()
    zs, ys, partner, sizes = [], [], [], set()
    masks: dict[str, list] = {name: [] for name in points}
    n = 0
    demos = (d for p in sorted(paths) for d in iter_demos(p, cameras=CAMERAS))
    for demo in tqdm(demos, desc="cache stream symbols", unit="demo"):
        steps = np.arange(0, len(demo.actions), stride)
        back = spacing // stride
        rows = np.arange(len(steps))
        partner.append(np.where(rows >= back, n + rows - back, -1))
        state = torch.from_numpy(np.asarray(demo.state, np.float32)[steps])
        per_z, per_y = [], []
        per_m: dict[str, list] = {name: [] for name in points}
        for k, cam in enumerate(CAMERAS):
            frames = demo.images[cam][steps]
            sizes.add(frames.shape[1:3])
            parts = [_symbols(bb, frames[i:i + batch]) for i in range(0, len(frames), batch)]
            per_z.append(torch.cat([p[0] for p in parts]))
            per_y.append(torch.cat([p[1] for p in parts]))
            u = torch.cat([p[2] for p in parts])
            u_prev = torch.cat([u[:back], u[:-back]]) if back < len(u) else u
            u_prev = torch.where(torch.from_numpy(rows >= back)[:, None, None, None], u_prev, u)
            for name, point in points.items():
                per_m[name].append(_masks(point.model, u, u_prev, state, k))
        zs.append(torch.stack(per_z, 1))
        ys.append(torch.stack(per_y, 1))
        for name in points:
            masks[name].append(torch.stack(per_m[name], 1))
        n += len(steps)
    if len(sizes) != 1:
        raise ValueError(f"demos mix frame sizes {sorted(sizes)}")
    (h, w), = sizes
    return SymbolCache(torch.cat(zs), torch.cat(ys), {k: torch.cat(v) for k, v in masks.items()},
                       np.concatenate(partner), int(h), {"files": sorted(paths), "stride": stride,
                                                         "spacing": spacing})


def cached(base: LoadedModel, points: dict[str, LoadedModel], paths: list[str], stride: int,
           spacing: int, directory: pathlib.Path) -> SymbolCache:
    hashes = [base.weights_hash] + [f"{k}:{v.weights_hash}" for k, v in sorted(points.items())]
    key = source_key(paths, stride, f"{spacing};{','.join(hashes)}", CACHE_FORMAT)
    path = pathlib.Path(directory) / f"symbols-{key}.safetensors"
    if path.exists():
        t, meta = load_file(str(path)), read_meta(path)
        cache = SymbolCache(t.pop("z"), t.pop("y"), {}, t.pop("partner").numpy(),
                            meta.pop("image_size"), meta)
        cache.masks = {k[len("mask."):]: v for k, v in t.items()}
    else:
        cache = build(base, points, paths, stride, spacing)
        tensors = {"z": cache.z, "y": cache.y, "partner": torch.from_numpy(cache.partner),
                   **{f"mask.{k}": v for k, v in cache.masks.items()}}
        write_tensors(path, tensors, {**cache.meta, "image_size": cache.image_size})
        log.info("wrote symbol cache %s (%d rows)", path, len(cache))
    cache.meta["data_key"] = key
    return cache


# ---- the rate of a batch ----------------------------------------------------------------
def stream_bits(bb, prior: TemporalPrior | None, data: SymbolCache, rows: np.ndarray,
                source: list[str]) -> dict[str, torch.Tensor]:
    """Bits of each (row, camera) frame coded after its partner, with the prior and with
    the backbone's own entropy models (same symbols, same masks). Rows need partners."""
    prev = data.partner[rows]
    b, k = len(rows), data.y.shape[1]
    flat = lambda t: t.flatten(0, 1)  # noqa: E731

    def mask_of(r):
        ms = [torch.ones_like(data.y[0], dtype=torch.bool) if s == UNMASKED else data.masks[s][i]
              for s, i in zip(source, r, strict=True)]
        return flat(torch.stack(ms)).float()

    eb, gc = bb.entropy_bottleneck, bb.gaussian_conditional
    med = eb.medians.view(1, -1, 1, 1)
    z, z_prev = flat(data.z[rows]).float(), flat(data.z[prev]).float()
    s, s_prev = flat(data.y[rows]).float(), flat(data.y[prev]).float()
    m, m_prev = mask_of(rows), mask_of(prev)
    with torch.no_grad():
        means, scales, _ = bb.hyper_synthesis(z + med)
        means_prev, _, _ = bb.hyper_synthesis(z_prev + med)
        _, z_lik = eb(z + med, training=False)
        base_y = -torch.log2(gc.likelihood(s, scales, torch.zeros_like(s))) * m
    out = {"base_y": base_y.flatten(1).sum(1).view(b, k),
           "base_z": -torch.log2(z_lik).flatten(1).sum(1).view(b, k)}
    if prior is not None:
        offsets, t_scales = prior.y_params(means, scales, (s_prev + means_prev) * m_prev, m_prev)
        y_bits = -torch.log2(gc.likelihood(s, t_scales, offsets)) * m
        z_means, z_scales = prior.z_params(z_prev)
        z_bits = -torch.log2(gc.likelihood(z, z_scales, z_means))
        out["y"] = y_bits.flatten(1).sum(1).view(b, k)
        out["z"] = z_bits.flatten(1).sum(1).view(b, k)
    return out


class TemporalTrainer:
    def __init__(self, cfg: TemporalTrainConfig, base: LoadedModel, train: SymbolCache,
                 val: SymbolCache):
        cfg.validate()
        self.cfg, self.base, self.train_data, self.val_data = cfg, base, train, val
        self.bb = base.model.backbone
        for p in self.bb.parameters():
            p.requires_grad_(False)
        self.bb.eval()
        torch.manual_seed(cfg.seed)
        self.prior = TemporalPrior(base.model.cfg.N, base.model.cfg.M, cfg.width)
        self.opt = torch.optim.AdamW(self.prior.parameters(), lr=cfg.lr, weight_decay=0.0)
        self.sources = [UNMASKED, *cfg.masks_from]
        missing = [s for s in cfg.masks_from if s not in train.masks]
        if missing:
            raise ConfigError(f"the symbol cache holds no masks of {missing}")
        self.out = pathlib.Path(cfg.out)
        self.step, self.history, self.wall_s = 0, [], 0.0
        if cfg.resume and (self.out / "last.safetensors").exists():
            self.step, self.history = _load_checkpoint(self.out, self.prior, self.opt)
            self.wall_s = self.history[-1].get("wall_s", 0.0) if self.history else 0.0
            log.info("resumed %s at step %d", self.out, self.step)
        elif (self.out / "last.safetensors").exists():
            raise ConfigError(f"{self.out} holds a run; pass --resume or choose another --out")
        rng = np.random.default_rng(cfg.seed)
        val_rows = np.flatnonzero(val.partner >= 0)
        self.val_index = rng.permutation(val_rows)[: cfg.val_rows]
        self.train_rows = np.flatnonzero(train.partner >= 0)

    def _sources(self, rng: np.random.Generator, n: int) -> list[str]:
        if not self.cfg.masks_from:
            return [UNMASKED] * n
        plain = rng.random(n) < self.cfg.unmasked_share
        pick = rng.integers(len(self.cfg.masks_from), size=n)
        return [UNMASKED if p else self.cfg.masks_from[i] for p, i in zip(plain, pick, strict=True)]

    def train_step(self) -> dict[str, float]:
        rng = np.random.default_rng([self.cfg.seed, self.step])
        rows = rng.choice(self.train_rows, size=self.cfg.batch)
        for g in self.opt.param_groups:
            g["lr"] = cosine_lr(self.step, self.cfg.steps, self.cfg.lr, self.cfg.min_lr)
        self.prior.train()
        bits = stream_bits(self.bb, self.prior, self.train_data, rows,
                           self._sources(rng, len(rows)))
        pixels = self.train_data.image_size ** 2
        loss = (bits["y"] + bits["z"]).mean() / pixels
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.prior.parameters(), 1.0)
        self.opt.step()
        self.step += 1
        base = ((bits["base_y"] + bits["base_z"]).mean() / pixels).item()
        return {"bpp": loss.item(), "base_bpp": base}

    @torch.no_grad()
    def evaluate(self) -> dict[str, Any]:
        """Held-out bpp per camera and per mask source, with the prior and without."""
        self.prior.eval()
        pixels = self.val_data.image_size ** 2
        out: dict[str, Any] = {}
        for source in self.sources:
            sums: dict[str, torch.Tensor] = {}
            for rows in np.array_split(self.val_index, max(1, len(self.val_index) // 32)):
                bits = stream_bits(self.bb, self.prior, self.val_data, rows,
                                   [source] * len(rows))
                for key, v in bits.items():
                    sums[key] = sums.get(key, 0) + v.sum(0)
            n = len(self.val_index)
            per = {k: (v / n / pixels).tolist() for k, v in sums.items()}
            bpp, base = np.add(per["y"], per["z"]), np.add(per["base_y"], per["base_z"])
            out[source] = {"bpp": bpp.tolist(), "base_bpp": base.tolist(),
                           "z_bpp": per["z"], "base_z_bpp": per["base_z"],
                           "bpp_total": float(bpp.mean()), "base_bpp_total": float(base.mean())}
            out[source]["saving"] = 1.0 - out[source]["bpp_total"] / out[source]["base_bpp_total"]
        return out

    def run(self, until: int | None = None) -> dict[str, Any]:
        last = run_checkpointed(self, until, "train temporal prior", lambda s: {
            "bpp": f"{s['bpp']:.4f}", "backbone": f"{s['base_bpp']:.4f}"})
        log.info("step %d: %s", self.step, _brief(last["val"]))
        return last

    def trained_module(self) -> torch.nn.Module:
        return self.prior

    def ship(self, path: pathlib.Path, data_key: str) -> str:
        from codec.zoo import save_temporal_prior

        manifest = {
            "model_id": f"temporal-{self.base.model_id}-s{self.step}",
            "trained": True, "stage": "temporal prior",
            "backbone": {"model_id": self.base.model_id,
                         "weights_hash": self.base.weights_hash},
            "how": {"command": "sparc train codec --stage temporal",
                    **dataclasses.asdict(self.cfg)},
            "data_key": data_key, "steps": self.step, "wall_s": round(self.wall_s, 1),
            "held_out": {"before": self.history[0]["val"], "after": self.history[-1]["val"],
                         "cameras": list(CAMERAS), "rows": int(len(self.val_index))},
        }
        return save_temporal_prior(self.prior, pathlib.Path(path), manifest)


def _brief(val: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v['bpp_total']:.4f} (backbone {v['base_bpp_total']:.4f})"
                     for k, v in val.items())
