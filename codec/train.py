"""Training of the learned codec.

Stage ``backbone``: rate-distortion training of the mean-scale hyperprior on camera
frames recorded with `sparc record` (every camera, one codec for all, paper App. A):
``loss = lambda * 255^2 * MSE + bpp``. With ``--policy-weight`` the distortion also counts
what the frozen policy sees: the error of its camera tokens on the decoded frame against
the raw frame's (:func:`perception_error`), so the encoder keeps the small objects the
policy localizes (a can of 3x3 pixels at the policy's 64² weighs nothing in a frame's
MSE, and an MSE-trained backbone drops it). The SPARC phases (decoder warm-up on the
policy's action loss, then joint training with the tilted rate loss) build on the
same loop and checkpoint format.

Checkpoints are safetensors (model and optimizer) plus a JSON sidecar; `--resume`
continues from the newest one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import pathlib
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from codec.models import bpp
from codec.sparc import SPARC, SparcConfig
from codec.zoo import save as save_zoo
from codec.zoo import weights_hash
from sparc_stream.config import ConfigError

log = logging.getLogger(__name__)


@dataclass
class BackboneTrainConfig:
    data: list[str] = field(default_factory=list, metadata={"help": "HDF5 demo files"})
    val_data: list[str] = field(default_factory=list, metadata={
        "help": "held-out demo files for the measured figures (seeds no training saw); "
                "without them --val-frames random training frames are held out"})
    out: str = field(default="runs/codec_backbone", metadata={"help": "output directory"})
    N: int = field(default=64, metadata={"help": "transform channels (and channels of z)"})
    M: int = field(default=96, metadata={"help": "channels of the latent y"})
    lmbda: float = field(default=0.004, metadata={"help": "rate-distortion trade-off lambda"})
    steps: int = field(default=4000, metadata={"help": "optimizer steps"})
    batch: int = field(default=8, metadata={"help": "frames per step"})
    lr: float = field(default=3e-4, metadata={"help": "peak learning rate (AdamW)"})
    min_lr: float = field(default=1e-6, metadata={"help": "cosine schedule floor"})
    frame_stride: int = field(default=2, metadata={"help": "use every k-th frame of a demo"})
    val_frames: int = field(default=64, metadata={"help": "held-out frames for bpp/PSNR"})
    distortion_size: int = field(default=0, metadata={
        "help": "measure the distortion on frames area-averaged to this side (the policy "
                "looks at 64²), so no bits go to detail it never sees; 0: full resolution"})
    full_res_weight: float = field(default=0.1, metadata={
        "help": "with --distortion-size: weight of the full-resolution MSE added to it, "
                "which keeps the decoded frame free of detail that averages away"})
    policy_weight: float = field(default=0.0, metadata={
        "help": "weight of the policy's perception in the distortion: the frozen policy's "
                "camera tokens of the decoded frame against the raw frame's, each token's "
                "squared error over its mean square (perception_error); 0: pixels only"})
    policy: str = field(default="", metadata={
        "help": "policy checkpoint whose action loss (SPARC phases) or camera tokens "
                "(--policy-weight) train the codec (default: shipped)"})
    checkpoint_every: int = field(default=250, metadata={"help": "steps between checkpoints"})
    threads: int = field(default=0, metadata={"help": "torch threads (0: torch's default)"})
    seed: int = field(default=0, metadata={"help": "random seed"})
    resume: bool = field(default=False, metadata={"help": "continue from out/last.safetensors"})
    init: str = field(default="", metadata={
        "help": "start from this zoo name or .safetensors backbone (fine-tuning; ignored "
                "when resuming)"})
    ship: str = field(default="", metadata={"help": "also write the final model to this zoo path"})

    def validate(self) -> None:
        if not self.data:
            raise ConfigError("--data: give at least one HDF5 demo file")
        for name in ("steps", "batch", "N", "M", "frame_stride"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"--{name} must be positive, got {getattr(self, name)}")
        if self.lmbda <= 0:
            raise ConfigError(f"--lmbda must be positive, got {self.lmbda}")
        if self.distortion_size < 0 or self.full_res_weight < 0 or self.policy_weight < 0:
            raise ConfigError("--distortion-size, --full-res-weight and --policy-weight must "
                              "not be negative")


def load_frames(paths: list[str], stride: int) -> np.ndarray:
    """All cameras' frames of every demo, every ``stride``-th step: (n, H, W, 3) uint8."""
    from sparc_stream.dataset import iter_demos

    frames = []
    for path in paths:
        for demo in iter_demos(path):
            for images in demo.images.values():
                frames.append(images[::stride])
    if not frames:
        raise ValueError(f"no frames in {paths}")
    return np.concatenate(frames)


def _to_tensor(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


def _downscaled(x: torch.Tensor, size: int) -> torch.Tensor:
    """Area averaging to ``size`` (what the policy does to its input); 0: unchanged."""
    if not size or size >= x.shape[-1]:
        return x
    return torch.nn.functional.interpolate(x, size=(size, size), mode="area")


def distortion(x_hat: torch.Tensor, x: torch.Tensor, size: int = 0,
               full_res_weight: float = 0.0) -> torch.Tensor:
    """MSE at ``size`` (0: full resolution), plus ``full_res_weight`` x the full MSE."""
    mse = torch.mean((x_hat - x) ** 2)
    if not size or size >= x.shape[-1]:
        return mse
    low = torch.mean((_downscaled(x_hat, size) - _downscaled(x, size)) ** 2)
    return low + full_res_weight * mse


# The frozen policy's view of frames: (B, 3, H, W) in [0, 1] -> tokens (B, T, d).
Perception = Callable[[torch.Tensor], torch.Tensor]


def perception_error(features: Perception, x_hat: torch.Tensor, x: torch.Tensor,
                     per_frame: bool = False) -> torch.Tensor:
    """How differently the policy sees ``x_hat`` and ``x``: per token, the squared error
    over the raw token's mean square, averaged over tokens (a keypoint token weighs as
    much as a pooled one). Gradients reach ``x_hat`` only."""
    with torch.no_grad():
        target = features(x)
        scale = target.pow(2).mean(-1).clamp_min(1e-8)
    err = ((features(x_hat) - target).pow(2).mean(-1) / scale).mean(-1)
    return err if per_frame else err.mean()


def rd_loss(out: dict, x: torch.Tensor, lmbda: float, size: int = 0,
            full_res_weight: float = 0.0, features: Perception | None = None,
            policy_weight: float = 0.0) -> tuple[torch.Tensor, dict]:
    n_pix = x.shape[2] * x.shape[3]
    rate = bpp(out["likelihoods"], n_pix).mean()
    dist = distortion(out["x_hat"], x, size, full_res_weight)
    stats = {"mse": dist.item()}
    if features is not None and policy_weight > 0:
        seen = perception_error(features, out["x_hat"].clamp(0, 1), x)
        dist = dist + policy_weight * seen
        stats["perception"] = seen.item()
    loss = lmbda * 255.0**2 * dist + rate
    return loss, {"bpp": rate.item(), **stats, "loss": loss.item()}


def _psnr(x_hat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    mse = ((x_hat - x) ** 2).flatten(1).mean(1)
    return 10 * torch.log10(1.0 / mse.clamp_min(1e-10))


@torch.no_grad()
def evaluate(model: SPARC, frames: np.ndarray, size: int = 0,
             features: Perception | None = None) -> dict:
    """Estimated bpp and PSNR of the rounded (inference) path on held-out frames; with
    ``size`` also the PSNR of both area-averaged to that side (``psnr_<size>``), with
    ``features`` the policy's perception error (``perception``)."""
    model.eval()
    rates, psnrs, low, seen = [], [], [], []
    for i in range(0, len(frames), 16):
        x = _to_tensor(frames[i:i + 16])
        out = model.backbone(x)
        x_hat = out["x_hat"].clamp(0, 1)
        rates.append(bpp(out["likelihoods"], x.shape[2] * x.shape[3]))
        psnrs.append(_psnr(x_hat, x))
        if size:
            low.append(_psnr(_downscaled(x_hat, size), _downscaled(x, size)))
        if features is not None:
            seen.append(perception_error(features, x_hat, x, per_frame=True))
    model.train()
    result = {"bpp": torch.cat(rates).mean().item(), "psnr": torch.cat(psnrs).mean().item()}
    if size:
        result[f"psnr_{size}"] = torch.cat(low).mean().item()
    if features is not None:
        result["perception"] = torch.cat(seen).mean().item()
    return result


def cosine_lr(step: int, steps: int, peak: float, floor: float, warmup: int = 100) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine from ``peak`` to ``floor``."""
    warm = min(1.0, (step + 1) / warmup)
    cos = 0.5 * (1 + math.cos(math.pi * min(step, steps) / steps))
    return warm * (floor + (peak - floor) * cos)


def _lr(cfg: BackboneTrainConfig, step: int) -> float:
    return cosine_lr(step, cfg.steps, cfg.lr, cfg.min_lr)


def _save_checkpoint(out: pathlib.Path, model, opt, step: int, cfg, history) -> None:
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(out / "last.safetensors"))
    opt_state = {}
    for i, st in enumerate(opt.state.values()):
        for k, v in st.items():
            if torch.is_tensor(v):
                opt_state[f"{i}.{k}"] = v.contiguous()
    save_file(opt_state, str(out / "last.optim.safetensors"))
    meta = {"step": step, "config": asdict(cfg), "history": history}
    (out / "last.json").write_text(json.dumps(meta, indent=2))


def _load_checkpoint(out: pathlib.Path, model, opt) -> tuple[int, list]:
    model.load_state_dict(load_file(str(out / "last.safetensors")))
    meta = json.loads((out / "last.json").read_text())
    saved = load_file(str(out / "last.optim.safetensors"))
    params = [p for g in opt.param_groups for p in g["params"]]
    for i, p in enumerate(params):
        if f"{i}.exp_avg" in saved:
            opt.state[p] = {k.split(".", 1)[1]: v for k, v in saved.items()
                            if k.startswith(f"{i}.")}
    return meta["step"], meta["history"]


def run_checkpointed(trainer, until: int | None, desc: str, postfix) -> dict:
    """The loop of a resumable trainer: train to ``trainer.cfg.steps`` (or stop at
    ``until``), measuring and checkpointing every ``cfg.checkpoint_every`` steps.

    ``trainer`` has ``cfg``, ``step``, ``history``, ``wall_s``, ``out``, ``opt``,
    ``train_step()`` -> stats, ``evaluate()`` -> held-out figures and
    ``trained_module()``; ``postfix(stats)`` gives the progress bar's figures.
    """
    cfg = trainer.cfg
    stop = cfg.steps if until is None else min(until, cfg.steps)
    if trainer.step == 0:
        trainer.history.append({"step": 0, "val": trainer.evaluate(), "wall_s": 0.0})
    t0, wall0 = time.monotonic(), trainer.wall_s
    bar = tqdm(total=cfg.steps, initial=trainer.step, desc=desc, unit="step", mininterval=5.0)
    window: list[dict] = []
    while trainer.step < stop:
        stats = trainer.train_step()
        window.append(stats)
        bar.update(1)
        bar.set_postfix(**postfix(stats))
        trainer.wall_s = wall0 + time.monotonic() - t0
        if trainer.step % cfg.checkpoint_every == 0 or trainer.step == stop:
            train_mean = {k: np.mean([w[k] for w in window], axis=0).tolist() for k in window[0]}
            window = []
            trainer.history.append({"step": trainer.step, "train": train_mean,
                                    "val": trainer.evaluate(), "wall_s": round(trainer.wall_s, 1)})
            log.info("%s: step %d", desc, trainer.step)
            _save_checkpoint(trainer.out, trainer.trained_module(), trainer.opt, trainer.step,
                             dataclasses.replace(cfg), trainer.history)
    bar.close()
    return trainer.history[-1]


def _init_backbone(model: SPARC | None, name: str) -> dict:
    """Copy a zoo model's backbone into ``model`` (None: a resumed run, which only
    names it again); what it was, for the manifest."""
    from codec.zoo import load

    start = load(name)
    if model is not None:
        try:
            model.backbone.load_state_dict(start.model.backbone.state_dict())
        except RuntimeError as e:  # other widths: say which, not a page of tensor shapes
            raise ConfigError(f"--init {name}: its backbone does not fit N={model.cfg.N}, "
                              f"M={model.cfg.M}: {str(e).splitlines()[0]}") from e
        log.info("initialised from %s (%s)", name, start.model_id)
    return {"model": name, "model_id": start.model_id, "weights_hash": start.weights_hash}


def train_backbone(cfg: BackboneTrainConfig, features: Perception | None = None,
                   policy: dict | None = None) -> dict:
    """``features``: the frozen policy's view (needed for --policy-weight; without the
    weight it is only measured), ``policy`` its model id and weights hash for the manifest."""
    cfg.validate()
    if cfg.policy_weight > 0 and features is None:
        raise ConfigError("--policy-weight needs the policy's camera features")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = pathlib.Path(cfg.out)
    frames = load_frames(cfg.data, cfg.frame_stride)
    order = rng.permutation(len(frames))
    if cfg.val_data:  # held-out demos: every 8th frame (a chunk apart), evenly thinned
        val, train = load_frames(cfg.val_data, 8), frames
        val = val[np.linspace(0, len(val) - 1, min(cfg.val_frames, len(val))).astype(int)]
    else:
        val, train = frames[order[:cfg.val_frames]], frames[order[cfg.val_frames:]]
    log.info("%d training frames, %d held out, %s", len(train), len(val), frames.shape[1:])
    model = SPARC(SparcConfig(N=cfg.N, M=cfg.M, use_selector=False)).train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=0.0)
    step, history = 0, []
    init_from = None
    if cfg.resume and (out / "last.safetensors").exists():
        step, history = _load_checkpoint(out, model, opt)
        log.info("resumed at step %d", step)
        started = json.loads((out / "last.json").read_text())["config"].get("init", "")
        if started:  # the run began as a fine-tune: its manifest still says of what
            init_from = _init_backbone(None, started)
    elif cfg.init:
        init_from = _init_backbone(model, cfg.init)
    t0, wall0 = time.time(), (history[-1].get("wall_s", 0.0) if history else 0.0)
    if step == 0:  # the curve against steps starts from what training starts from
        ev = evaluate(model, val, cfg.distortion_size, features)
        history.append({"step": 0, **{f"val_{k}": v for k, v in ev.items()}, "wall_s": 0.0})
    bar = tqdm(total=cfg.steps, initial=step, desc="train codec backbone", unit="step")
    while step < cfg.steps:
        batch = _to_tensor(train[rng.integers(0, len(train), cfg.batch)])
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        loss, stats = rd_loss(model.backbone(batch), batch, cfg.lmbda, cfg.distortion_size,
                              cfg.full_res_weight, features, cfg.policy_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        bar.update(1)
        bar.set_postfix(bpp=f"{stats['bpp']:.3f}", mse=f"{stats['mse']:.5f}",
                        **({"seen": f"{stats['perception']:.4f}"} if "perception" in stats else {}))
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            ev = evaluate(model, val, cfg.distortion_size, features)
            history.append({"step": step, **stats, **{f"val_{k}": v for k, v in ev.items()},
                            "wall_s": wall0 + time.time() - t0})
            log.info("step %d: held-out %s", step,
                     ", ".join(f"{k} {v:.4f}" for k, v in ev.items()))
            _save_checkpoint(out, model, opt, step, cfg, history)
    bar.close()
    final = evaluate(model, val, cfg.distortion_size, features)
    result = {"steps": step, "val": final, "history": history,
              "weights_hash": weights_hash(model.state_dict())}
    if cfg.ship:
        model.eval()
        model.update()
        manifest = {
            # A fine-tune names what it started from: its steps come on top of those.
            # Its own lambda and distortion side tell the rungs of one ladder apart.
            "model_id": (f"{init_from['model_id']}-ft{step}" if init_from is not None
                         else f"hyperprior-N{cfg.N}M{cfg.M}-s{step}") + f"-l{cfg.lmbda:g}"
            + (f"-d{cfg.distortion_size}" if cfg.distortion_size else "")
            + (f"-p{cfg.policy_weight:g}" if cfg.policy_weight else ""),
            "trained": True, "stage": "backbone",
            "how": {"command": "sparc train codec --stage backbone", **asdict(cfg)},
            "frames": {"train": int(len(train)), "held_out": int(len(val)),
                       "size": list(frames.shape[1:3])},
            "held_out_estimate": final, "wall_s_this_run": time.time() - t0,
            "wall_s": wall0 + time.time() - t0,  # every run of it, resumes included
            # the held-out curve against steps, to see whether training has converged
            "held_out_curve": [{k: v for k, v in h.items() if k == "step" or k == "wall_s"
                                or k.startswith("val_")} for h in history],
        }
        if init_from is not None:
            manifest["init"] = init_from
        if policy is not None:  # whose eyes the perception term (and its figure) used
            manifest["policy"] = policy
        save_zoo(model, pathlib.Path(cfg.ship), manifest)
        log.info("shipped %s", cfg.ship)
    return result


def ship_sparc_from_backbone(backbone: str, ship: str, seed: int = 0) -> str:
    """A SPARC zoo model: a trained backbone plus a fixed-seed, not yet trained selector.

    The selector starts with a positive output bias (keep everything), so until the
    SPARC phases train it this model codes like its backbone; the manifest says so.
    """
    from codec.zoo import load

    base = load(backbone)
    cfg = SparcConfig(**{**base.model.cfg.to_dict(), "use_selector": True})
    torch.manual_seed(seed)
    model = SPARC(cfg)
    model.backbone.load_state_dict(base.model.backbone.state_dict())
    model.eval()
    model.update()
    manifest = {
        "model_id": base.model_id.replace("hyperprior", "sparc", 1) + f"-sel-init{seed}",
        "trained": True, "stage": "backbone + initial selector",
        "selector_trained": False, "backbone": {"path": backbone, "model_id": base.model_id,
                                                "weights_hash": base.weights_hash},
        "how": {"command": "sparc train codec --stage sparc-init", "backbone": backbone,
                "seed": seed},
        "held_out_estimate": base.manifest.get("held_out_estimate"),
    }
    return save_zoo(model, pathlib.Path(ship), manifest)
