"""What a frozen backbone computes for every recorded frame, computed once.

SPARC's phases train the synthesis transform and the mask selector on top of a
frozen analysis transform, hyper-codec and entropy model (paper §4.2). For a
given frame those give the same quantized latent ``y_hat``, hyper-decoder
feature ``u``, per-entry bits ``b`` and hyper-latent bits at every step, so
they are computed here once per (backbone, demo files) and kept on disk; a
training step then costs only selector + synthesis + policy.

Rows are the demos' steps taken every ``stride``; each holds all cameras in
``CAMERAS`` order. The per-step robot state and actions of every step are kept
beside them (action chunks start at any cached step and run on past it).
Everything is quantized as at inference (rounding, not noise), so the decoder
trains on exactly the latents the stream sends.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
from dataclasses import dataclass

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from codec.sparc import SPARC
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)

CACHE_FORMAT = "sparc-latent-cache/1"


@dataclass
class LatentCache:
    y_hat: torch.Tensor  # (R, K, M, h, w) float16, quantized latent
    u: torch.Tensor  # (R, K, U, h, w) float16, hyper-decoder penultimate feature
    bits: torch.Tensor  # (R, K, M, h, w) float16, -log2 p of each entry of y_hat
    z_bits: torch.Tensor  # (R, K) float32, bits of the hyper-latent
    row_step: np.ndarray  # (R,) index of the row's step in the per-step arrays
    state: np.ndarray  # (S, STATE_DIM) float32, raw robot state per step
    actions: np.ndarray  # (S, ACTION_DIM) float32
    episode: np.ndarray  # (S,) int64
    episode_start: np.ndarray  # (S,) int64
    episode_end: np.ndarray  # (S,) int64, exclusive
    instructions: list[str]  # per episode
    tasks: list[str]  # per episode
    image_size: int
    meta: dict

    def __len__(self) -> int:
        return len(self.row_step)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.meta["cameras"])

    def partner_rows(self, spacing: int) -> np.ndarray:
        """Per row, the row of the frame ``spacing`` steps earlier in the same episode
        (what the stream sent before it), or -1 where the episode has none (a refresh)."""
        row_of_step = np.full(len(self.state), -1, np.int64)
        row_of_step[self.row_step] = np.arange(len(self.row_step))
        earlier = self.row_step - spacing
        ok = earlier >= self.episode_start[self.row_step]
        return np.where(ok, row_of_step[np.maximum(earlier, 0)], -1)

    def task_weights(self) -> np.ndarray:
        """Row sampling probabilities giving every task the same share (as the policy's)."""
        task = np.asarray(self.tasks)[self.episode[self.row_step]]
        _, inverse, counts = np.unique(task, return_inverse=True, return_counts=True)
        w = 1.0 / counts[inverse]
        return w / w.sum()


def source_key(paths: list[str], stride: int, backbone_hash: str,
               kind: str = CACHE_FORMAT) -> str:
    """Identifies a cache: its kind, the weights it was made with (``backbone_hash``),
    the files (name, size, mtime) and the stride."""
    h = hashlib.sha256(f"{kind};{backbone_hash};{stride}".encode())
    for p in sorted(paths):
        st = os.stat(p)
        h.update(f";{os.path.abspath(p)}:{st.st_size}:{int(st.st_mtime)}".encode())
    return h.hexdigest()[:16]


@torch.no_grad()
def _encode(model: SPARC, frames: np.ndarray) -> dict[str, torch.Tensor]:
    """(T, H, W, 3) uint8 -> y_hat, u, bits (T, ...) and z bits (T,), inference rounding."""
    bb = model.backbone
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    y = bb.g_a(x)
    z_hat, z_lik = bb.entropy_bottleneck(bb.h_a(y), training=False)
    means, scales, u = bb.hyper_synthesis(z_hat)
    y_hat, y_lik = bb.gaussian_conditional(y, scales, means, training=False)
    return {"y_hat": y_hat.half(), "u": u.half(), "bits": (-torch.log2(y_lik)).half(),
            "z_bits": -torch.log2(z_lik).flatten(1).sum(1)}


def build(model: SPARC, paths: list[str], stride: int = 2, batch: int = 64) -> LatentCache:
    """Run the frozen backbone over every ``stride``-th step of every demo in ``paths``."""
    from sparc_stream.dataset import iter_demos

    if stride < 1:
        raise ValueError(f"stride must be positive, got {stride}")
    model.eval()
    parts: dict[str, list] = {k: [] for k in ("y_hat", "u", "bits", "z_bits")}
    row_step, state, actions, episode, starts, ends = [], [], [], [], [], []
    instructions, tasks, sizes = [], [], set()
    n = 0
    paths = sorted(paths)  # the cache key does not depend on the order given
    demos = (d for p in paths for d in iter_demos(p, cameras=CAMERAS))
    for e, demo in enumerate(tqdm(demos, desc="cache backbone latents", unit="demo")):
        t = len(demo.actions)
        steps = np.arange(0, t, stride)
        per_camera = []
        for cam in CAMERAS:
            frames = demo.images[cam][steps]
            sizes.add(frames.shape[1:3])
            coded = [_encode(model, frames[i:i + batch]) for i in range(0, len(frames), batch)]
            per_camera.append({k: torch.cat([c[k] for c in coded]) for k in coded[0]})
        for k in parts:
            parts[k].append(torch.stack([pc[k] for pc in per_camera], dim=1))
        row_step.append(n + steps)
        state.append(np.asarray(demo.state, np.float32))
        actions.append(np.asarray(demo.actions, np.float32))
        episode.append(np.full(t, e))
        starts.append(np.full(t, n))
        ends.append(np.full(t, n + t))
        instructions.append(demo.instruction)
        tasks.append(demo.task)
        n += t
    if not tasks:
        raise ValueError(f"no demos in {paths}")
    if len(sizes) != 1:
        raise ValueError(f"demos mix frame sizes {sorted(sizes)}")
    h, w = sizes.pop()
    if h != w:
        raise ValueError(f"frames must be square, got {h}x{w}")
    return LatentCache(
        *(torch.cat(parts[k]) for k in ("y_hat", "u", "bits", "z_bits")),
        row_step=np.concatenate(row_step), state=np.concatenate(state),
        actions=np.concatenate(actions), episode=np.concatenate(episode).astype(np.int64),
        episode_start=np.concatenate(starts).astype(np.int64),
        episode_end=np.concatenate(ends).astype(np.int64),
        instructions=instructions, tasks=tasks, image_size=int(h),
        meta={"format": CACHE_FORMAT, "files": list(paths), "stride": stride,
              "cameras": list(CAMERAS), "episodes": len(tasks), "steps": n})


@torch.no_grad()
def teacher_features(cache: LatentCache, features, key: str, directory: pathlib.Path,
                     batch: int = 64) -> torch.Tensor:
    """``features`` of the raw frames of every cached row, (R, K, ...) float16, on disk
    under ``key`` (the caller's: policy weights + this cache's data key).

    ``features`` maps (B, K, 3, H, W) in [0, 1] to (B, K, ...), e.g. what a frozen
    policy sees of each camera; rows are read from the cache's own demo files.
    """
    from sparc_stream.dataset import iter_demos

    path = pathlib.Path(directory) / f"teacher-{key}.safetensors"
    if path.exists():
        return load_file(str(path))["features"]
    stride, parts = cache.meta["stride"], []
    demos = (d for p in cache.meta["files"] for d in iter_demos(p, cameras=cache.cameras))
    for demo in tqdm(demos, desc="cache raw-frame features", unit="demo"):
        steps = np.arange(0, len(demo.actions), stride)
        frames = np.stack([demo.images[c][steps] for c in cache.cameras], 1)  # (T, K, H, W, 3)
        for i in range(0, len(steps), batch):
            x = torch.from_numpy(np.ascontiguousarray(frames[i:i + batch]))
            parts.append(features(x.permute(0, 1, 4, 2, 3).float() / 255.0).half())
    out = torch.cat(parts)
    if len(out) != len(cache):
        raise ValueError(f"{len(out)} rows of features for a cache of {len(cache)} rows")
    write_tensors(path, {"features": out})
    return out


_ARRAYS = ("row_step", "state", "actions", "episode", "episode_start", "episode_end")


def write_tensors(path: pathlib.Path, tensors: dict[str, torch.Tensor],
                  meta: dict | None = None) -> None:
    """Write a cache file whole or not at all (a temporary beside it, then a rename),
    with ``meta`` as JSON in the safetensors header."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp),
              metadata=None if meta is None else {"meta": json.dumps(meta)})
    os.replace(tmp, path)


def read_meta(path: pathlib.Path) -> dict:
    """The JSON ``meta`` that :func:`write_tensors` put in a file's header."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return json.loads((f.metadata() or {}).get("meta", "{}"))


def save(cache: LatentCache, path: pathlib.Path) -> None:
    tensors = {"y_hat": cache.y_hat, "u": cache.u, "bits": cache.bits, "z_bits": cache.z_bits}
    tensors.update({k: torch.from_numpy(np.ascontiguousarray(getattr(cache, k)))
                    for k in _ARRAYS})
    meta = {**cache.meta, "instructions": cache.instructions, "tasks": cache.tasks,
            "image_size": cache.image_size}
    write_tensors(path, tensors, meta)


def load(path: pathlib.Path) -> LatentCache:
    meta = read_meta(path)
    if meta.get("format") != CACHE_FORMAT:
        raise ValueError(f"{path}: not a {CACHE_FORMAT} file")
    t = load_file(str(path))
    return LatentCache(
        t["y_hat"], t["u"], t["bits"], t["z_bits"],
        **{k: t[k].numpy() for k in _ARRAYS},
        instructions=meta.pop("instructions"), tasks=meta.pop("tasks"),
        image_size=int(meta.pop("image_size")), meta=meta)


def cached(model: SPARC, backbone_hash: str, paths: list[str], stride: int,
           directory: pathlib.Path) -> LatentCache:
    """The cache of these files under this backbone: loaded when on disk, else built."""
    key = source_key(paths, stride, backbone_hash)
    path = pathlib.Path(directory) / f"latents-{key}.safetensors"
    if path.exists():
        log.info("latent cache %s", path)
        cache = load(path)
    else:
        cache = build(model, paths, stride)
        cache.meta["backbone_hash"] = backbone_hash
        save(cache, path)
        log.info("wrote latent cache %s (%d rows)", path, len(cache))
    cache.meta["data_key"] = key  # what a manifest records as the data it was trained on
    return cache
