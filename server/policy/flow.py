"""The default policy: a small multi-camera, language- and state-conditioned
flow-matching action-chunk model (a pi0-shaped policy, sized for CPUs).

Tokens: ``pool²`` per camera from a shared CNN (+ a learned camera embedding
and patch position), one for the normalized robot state, up to
``max_instruction_tokens`` word tokens, and ``chunk_size`` noisy-action tokens
carrying the flow time. A pre-norm transformer mixes them; the action tokens'
outputs are the velocity field. Flow matching (Lipman et al. 2023, with pi0's
convention of interpolating noise -> actions):

    x_t = t·x₁ + (1 - t)·x₀,  x₀ ~ N(0, I),  v* = x₁ - x₀,  L = ‖v_θ(x_t, t, o) - v*‖²

Inference integrates dx/dt = v_θ from t = 0 to 1 with ``flow_steps`` Euler
steps from seeded noise, so the same observation always gives the same chunk.

Delay conditioning (training-time real-time chunking, Black et al. 2025,
arXiv 2512.05964): every action token carries its own flow time. A policy
trained with ``max_delay`` D > 0 draws a delay d ∈ [0, D] per example; the
first d actions of the expert chunk are given clean (their flow time is 1,
"already data") and the loss is taken on the rest. At inference the d actions
the robot is already committed to (its queue between the observation and the
answer's arrival) are written into the prefix at every Euler step with time 1,
so the chunk continues the motion the robot is actually making. d = 0 is the
plain policy; no extra inference cost for any d.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from server.policy.base import Policy, PolicyInputError, check_observation, tensors_hash
from server.policy.modules import (
    CameraEncoder,
    Normalizer,
    TimeEmbedding,
    random_shift,
    resize,
)
from server.policy.tokenizer import PAD, UNK, WordTokenizer
from sparc_stream.types import ACTION_DIM, CAMERAS, STATE_DIM, ActionChunk, Observation

log = logging.getLogger(__name__)

MODEL_ID = "sparc-flow-chunk/1"


@dataclass
class FlowPolicyConfig:
    cameras: tuple[str, ...] = CAMERAS
    image_size: int = 128  # camera frames the policy is trained on
    input_size: int = 64  # frames are area-downscaled to this inside the policy
    chunk_size: int = 16
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM
    d_model: int = 192
    n_layers: int = 4
    n_heads: int = 6
    ff_mult: int = 4
    dropout: float = 0.0
    cnn_channels: tuple[int, ...] = (16, 32, 64, 128)
    cnn_strides: tuple[int, ...] = (2, 2, 2, 1)  # 64² -> 8x8 feature maps
    pool: int = 2  # average-pooled tokens per camera = pool²
    keypoints: int = 32  # spatial-softmax keypoints per camera (one extra token; 0: none)
    vocab: tuple[str, ...] = (PAD, UNK)
    max_instruction_tokens: int = 12
    flow_steps: int = 10  # Euler steps at inference
    time_beta: float = 1.5  # t = 1 - u^(1/β): more weight on the noisy end, as pi0 does
    shift_pad: int = 4  # random-shift augmentation (pixels at input_size), training only
    seed: int = 0  # seed of the inference noise
    # Longest committed prefix (actions) the policy was trained to condition on; 0: none
    # (a policy from before delay conditioning, or trained without it).
    max_delay: int = 0
    # Inference only: "rtc" steers sampling towards the committed prefix and the rest of the
    # previous chunk by inference-time real-time chunking (Black et al. 2025, arXiv
    # 2506.07339: vector-Jacobian guidance, exponential prefix weights, weight <= beta),
    # for policies trained without delays; "none": the committed prefix is conditioned on.
    guidance: str = "none"
    guidance_beta: float = 5.0

    def delay_weights(self) -> list[float]:
        """Training distribution of the delay d = 0..max_delay: linearly more weight on small
        d (d = 0, the lockstep case, weighs most), as the RTC paper weights towards small d."""
        w = [float(self.max_delay + 1 - d) for d in range(self.max_delay + 1)]
        return [x / sum(w) for x in w]

    def validate(self) -> None:
        if not self.cameras:
            raise ValueError("a policy needs at least one camera")
        for name in ("image_size", "input_size", "chunk_size", "d_model", "n_layers",
                     "n_heads", "flow_steps", "pool", "max_instruction_tokens"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.d_model % self.n_heads or self.d_model % 2:
            raise ValueError(f"d_model {self.d_model} must be even and divisible by "
                             f"n_heads {self.n_heads}")
        if self.time_beta <= 0:
            raise ValueError(f"time_beta must be positive, got {self.time_beta}")
        if self.guidance not in ("none", "rtc") or self.guidance_beta <= 0:
            raise ValueError(f"guidance must be none or rtc with beta > 0, got "
                             f"{self.guidance!r}, {self.guidance_beta}")
        if not 0 <= int(self.max_delay) < int(self.chunk_size):
            raise ValueError(f"max_delay must be in [0, chunk_size={self.chunk_size}), "
                             f"got {self.max_delay}")

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlowPolicyConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"unknown policy config keys {unknown}")
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        cfg = cls(**values)
        cfg.validate()
        return cfg


def _trim_padding(ids: torch.Tensor) -> torch.Tensor:
    """Drop trailing all-<pad> columns: padded keys are masked anyway, and every token
    saved is a trunk position less at each of the flow steps."""
    used = (ids != 0).any(dim=0).nonzero()
    return ids[:, : int(used.max()) + 1 if len(used) else 1]


def prefix_weights(start: int, end: int, total: int) -> torch.Tensor:
    """RTC's exponential prefix schedule over a chunk of ``total``: 1 before ``start`` (the
    committed actions), decaying to 0 at ``end`` (where the previous chunk ends), 0 after."""
    start = min(start, end)
    i = torch.arange(total, dtype=torch.float64)
    w = ((start - 1 - i) / (end - start + 1) + 1).clamp(0.0, 1.0)
    w = w * torch.expm1(w) / (math.e - 1)
    return torch.where(i >= end, torch.zeros_like(w), w).float()


class FlowPolicy(nn.Module, Policy):
    def __init__(self, config: FlowPolicyConfig):
        super().__init__()
        config.validate()
        self.config = config
        d = config.d_model
        self.tokenizer = WordTokenizer(config.vocab, config.max_instruction_tokens)
        self.state_norm = Normalizer(config.state_dim)
        self.action_norm = Normalizer(config.action_dim)

        self.camera_encoder = CameraEncoder(config.cnn_channels, config.cnn_strides,
                                            config.pool, d, config.keypoints)
        n_patch = self.camera_encoder.tokens
        self.camera_emb = nn.Parameter(torch.randn(len(config.cameras), d) * 0.02)
        self.patch_pos = nn.Parameter(torch.randn(n_patch, d) * 0.02)
        self.state_proj = nn.Sequential(nn.Linear(config.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.word_emb = nn.Embedding(len(config.vocab), d)
        self.word_pos = nn.Parameter(torch.randn(config.max_instruction_tokens, d) * 0.02)

        self.time_emb = TimeEmbedding(d)
        self.action_proj = nn.Linear(config.action_dim, d)
        self.action_mix = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, d))
        self.action_pos = nn.Parameter(torch.randn(config.chunk_size, d) * 0.02)

        layer = nn.TransformerEncoderLayer(
            d, config.n_heads, config.ff_mult * d, config.dropout,
            activation="gelu", batch_first=True, norm_first=True,
        )
        self.trunk = nn.TransformerEncoder(layer, config.n_layers, enable_nested_tensor=False)
        self.final_norm = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, config.action_dim)

    # -- Policy properties -------------------------------------------------
    @property
    def model_id(self) -> str:
        return MODEL_ID

    @property
    def weights_hash(self) -> str:
        return tensors_hash(self.state_dict())

    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.config.cameras)

    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def max_delay(self) -> int:
        """Longest committed prefix ``infer`` accepts (0: the policy takes none)."""
        return int(self.config.max_delay)

    @property
    def max_committed(self) -> int:
        """Longest committed prefix a robot should send: ``max_delay``, or with RTC
        guidance a chunk less one action (guidance steers towards any prefix)."""
        return self.config.chunk_size - 1 if self.config.guidance == "rtc" else self.max_delay

    @property
    def device(self) -> torch.device:
        return self.action_out.weight.device

    def tokenize(self, instructions: list[str]) -> torch.Tensor:
        return self.tokenizer(instructions).to(self.device)

    def set_normalization(self, state_mean, state_std, action_mean, action_std) -> None:
        self.state_norm.set_stats(torch.as_tensor(state_mean), torch.as_tensor(state_std))
        self.action_norm.set_stats(torch.as_tensor(action_mean), torch.as_tensor(action_std))

    # -- model ---------------------------------------------------------------
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """(B, K, 3, H, W) in [0, 1] -> (B, K, 3, s, s) at the policy's input size."""
        b, k = images.shape[:2]
        x = resize(images.flatten(0, 1), self.config.input_size)
        return x.view(b, k, *x.shape[1:])

    def camera_features(self, images: torch.Tensor, augment: bool = False,
                        generator: torch.Generator | None = None) -> torch.Tensor:
        """What the policy sees of each camera: (B, K, 3, H, W) -> (B, K, tokens, d)."""
        b, k = images.shape[:2]
        x = self.preprocess(images).flatten(0, 1)
        if augment:
            x = random_shift(x, self.config.shift_pad, generator)
        return self.camera_encoder(x).view(b, k, -1, self.config.d_model)

    def encode_observation(
        self, images: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
        augment: bool = False, generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Prefix tokens (B, N, d) and their padding mask (B, N), True = ignore."""
        feats = self.camera_features(images, augment, generator)
        b = images.shape[0]
        feats = feats + self.camera_emb[None, :, None, :] + self.patch_pos[None, None, :, :]
        state_tok = self.state_proj(self.state_norm.normalize(state))[:, None, :]
        instruction_ids = _trim_padding(instruction_ids)
        words = self.word_emb(instruction_ids) + self.word_pos[None, : instruction_ids.shape[1]]
        tokens = torch.cat([feats.flatten(1, 2), state_tok, words], dim=1)
        pad = torch.cat([
            torch.zeros(b, feats.shape[1] * feats.shape[2] + 1, dtype=torch.bool,
                        device=tokens.device),
            instruction_ids == 0,
        ], dim=1)
        return tokens, pad

    def velocity(self, prefix: torch.Tensor, prefix_pad: torch.Tensor, x_t: torch.Tensor,
                 t: torch.Tensor) -> torch.Tensor:
        """v_θ(x_t, t, o): (B, chunk, action_dim) in normalized action units.

        ``t`` is one flow time per example (B,) or one per action token (B, chunk)."""
        b, c, _ = x_t.shape
        if t.ndim == 1:
            t = t[:, None].expand(b, c)
        temb = self.time_emb(t.reshape(-1)).view(b, c, -1)
        a = self.action_mix(torch.cat([self.action_proj(x_t), temb], dim=-1)) + self.action_pos
        h = self.trunk(
            torch.cat([prefix, a], dim=1),
            src_key_padding_mask=torch.cat(
                [prefix_pad, torch.zeros(b, c, dtype=torch.bool, device=a.device)], dim=1),
        )
        return self.action_out(self.final_norm(h[:, -c:]))

    def _unpack(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, ...]:
        for key in ("images", "state", "actions"):
            if key not in batch:
                raise PolicyInputError(f"batch lacks {key!r}; has {sorted(batch)}")
        images, state, actions = batch["images"], batch["state"], batch["actions"]
        if "instruction_ids" in batch:
            ids = batch["instruction_ids"]
        elif "instruction" in batch:
            ids = self.tokenize(list(batch["instruction"]))
        else:
            raise PolicyInputError("batch needs 'instruction_ids' or 'instruction'")
        k, c, a = len(self.config.cameras), self.config.chunk_size, self.config.action_dim
        b = images.shape[0] if images.ndim == 5 else -1
        if images.ndim != 5 or images.shape[1] != k or images.shape[2] != 3:
            raise PolicyInputError(f"images must be (B, {k}, 3, H, W), got {tuple(images.shape)}")
        if tuple(state.shape) != (b, self.config.state_dim):
            raise PolicyInputError(f"state must be ({b}, {self.config.state_dim}), "
                                   f"got {tuple(state.shape)}")
        if tuple(actions.shape) != (b, c, a):
            raise PolicyInputError(f"actions must be ({b}, {c}, {a}), got {tuple(actions.shape)}")
        if ids.ndim != 2 or ids.shape[0] != b:
            raise PolicyInputError(f"instruction_ids must be ({b}, L), got {tuple(ids.shape)}")
        mask = batch.get("action_mask")
        if mask is not None and tuple(mask.shape) != (b, c):
            raise PolicyInputError(f"action_mask must be ({b}, {c}), got {tuple(mask.shape)}")
        delay = batch.get("delay")
        if delay is not None and tuple(delay.shape) != (b,):
            raise PolicyInputError(f"delay must be ({b},), got {tuple(delay.shape)}")
        return images, state, ids, actions, mask, delay

    def sample_time(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        u = torch.rand(n, generator=generator)
        return ((1.0 - u.pow(1.0 / self.config.time_beta)) * 0.999).to(self.device)

    def sample_delay(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """Training delays (n,) drawn from ``config.delay_weights()`` (all 0 without)."""
        if self.max_delay == 0:
            return torch.zeros(n, dtype=torch.long, device=self.device)
        w = torch.tensor(self.config.delay_weights())
        return torch.multinomial(w, n, replacement=True, generator=generator).to(self.device)

    def action_loss(self, batch: Mapping[str, Any],
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """Flow-matching loss of the expert chunk. Random-shift augmentation runs only in
        ``train()`` mode: a codec trained through a frozen policy should call ``eval()``.

        A policy with ``max_delay`` > 0 draws a committed prefix length per example (or
        takes ``batch['delay']``): those actions are given clean at flow time 1 and left
        out of the loss."""
        images, state, ids, actions, mask, delay = self._unpack(batch)
        prefix, pad = self.encode_observation(images, state, ids, augment=self.training,
                                              generator=generator)
        x1 = self.action_norm.normalize(actions)
        x0 = torch.randn(x1.shape, generator=generator).to(x1)
        b, c = x1.shape[:2]
        t = self.sample_time(b, generator)[:, None].expand(b, c)
        if delay is None:
            delay = self.sample_delay(b, generator)
        committed = torch.arange(c, device=x1.device)[None, :] < delay.to(x1.device)[:, None]
        t = torch.where(committed, torch.ones_like(t), t)
        x_t = t[..., None] * x1 + (1.0 - t[..., None]) * x0
        err = (self.velocity(prefix, pad, x_t, t) - (x1 - x0)).pow(2).mean(dim=-1)
        m = ~committed if mask is None else mask.to(torch.bool) & ~committed
        m = m.to(err.dtype)
        return (err * m).sum() / m.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(self, images: torch.Tensor, state: torch.Tensor, instruction_ids: torch.Tensor,
               generator: torch.Generator | None = None,
               committed: torch.Tensor | None = None) -> torch.Tensor:
        """Euler-integrate the flow from noise: raw actions (B, chunk, action_dim) in [-1, 1].

        ``committed`` (B, d, action_dim), raw actions the robot executes before this chunk
        can arrive, is held clean at flow time 1 in the first d tokens at every step."""
        obs_tokens, pad = self.encode_observation(images, state, instruction_ids)
        b, c, a = images.shape[0], self.config.chunk_size, self.config.action_dim
        x = torch.randn((b, c, a), generator=generator).to(obs_tokens)
        d = 0 if committed is None else int(committed.shape[1])
        if d:
            clean = self.action_norm.normalize(committed.to(x))
        dt = 1.0 / self.config.flow_steps
        for i in range(self.config.flow_steps):
            t = torch.full((b, c), i * dt, device=x.device)
            if d:
                x[:, :d] = clean
                t[:, :d] = 1.0
            x = x + dt * self.velocity(obs_tokens, pad, x, t)
        if d:
            x[:, :d] = clean
        return self.action_norm.denormalize(x).clamp(-1.0, 1.0)

    def sample_guided(self, images: torch.Tensor, state: torch.Tensor,
                      instruction_ids: torch.Tensor, target: torch.Tensor, delay: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
        """Inference-time RTC: Euler steps whose velocity is corrected towards ``target``
        (B, n, action_dim) raw, the previous chunk from this step on, by the vector-Jacobian
        product of the weighted error of the predicted clean chunk. Weights: 1 on the
        ``delay`` committed actions, decaying exponentially to 0 at n, 0 beyond."""
        obs_tokens, pad = self.encode_observation(images, state, instruction_ids)
        b, c, a = images.shape[0], self.config.chunk_size, self.config.action_dim
        n = min(int(target.shape[1]), c)
        y = torch.zeros((b, c, a), dtype=obs_tokens.dtype, device=obs_tokens.device)
        y[:, :n] = self.action_norm.normalize(target[:, :n].to(y))
        w = prefix_weights(delay, n, c).to(y)[None, :, None]
        beta = self.config.guidance_beta
        x = torch.randn((b, c, a), generator=generator).to(obs_tokens)
        dt = 1.0 / self.config.flow_steps
        obs_tokens = obs_tokens.detach()
        for i in range(self.config.flow_steps):
            t = i * dt
            with torch.enable_grad():
                xg = x.detach().requires_grad_(True)
                v = self.velocity(obs_tokens, pad, xg, torch.full((b,), t, device=x.device))
                x1 = xg + (1.0 - t) * v
                (g,) = torch.autograd.grad(x1, xg, grad_outputs=(y - x1).detach() * w)
            inv_r2 = (t**2 + (1 - t) ** 2) / (1 - t) ** 2
            weight = min(((1 - t) / t if t > 0 else beta) * inv_r2, beta)
            x = x + dt * (v.detach() + weight * g)
        return self.action_norm.denormalize(x).clamp(-1.0, 1.0)

    def check_committed(self, committed: np.ndarray | None) -> np.ndarray | None:
        """The observation's committed prefix as (d, action_dim) float32, refused when this
        policy cannot condition on it (trained without delays, or d > max_delay; with RTC
        guidance, d > max_committed)."""
        if committed is None:
            return None
        arr = np.asarray(committed, dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] != self.config.action_dim:
            raise PolicyInputError(f"committed actions must be (d, {self.config.action_dim}), "
                                   f"got {arr.shape}")
        if self.config.guidance == "rtc" and len(arr) > self.max_committed:
            raise PolicyInputError(f"{len(arr)} committed actions, over the "
                                   f"{self.max_committed} RTC guidance can steer towards")
        if self.config.guidance != "rtc" and len(arr) > self.max_delay:
            raise PolicyInputError(
                f"{len(arr)} committed actions but this policy conditions on at most "
                f"{self.max_delay} (its manifest's max_delay); retrain it with "
                f"`sparc train policy --max-delay` or send fewer")
        if not np.all(np.isfinite(arr)):
            raise PolicyInputError("committed actions are not finite")
        return arr if len(arr) else None

    def infer(self, observation: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        check_observation(observation, self.cameras, self.config.state_dim)
        frames = np.stack([observation.images[c] for c in self.cameras])  # (K, H, W, 3)
        images = torch.from_numpy(frames).to(self.device).permute(0, 3, 1, 2)[None].float() / 255
        state = torch.as_tensor(np.asarray(observation.state, dtype=np.float32),
                                device=self.device)[None]
        ids = self.tokenize([observation.instruction])
        generator = torch.Generator().manual_seed(self.config.seed)
        was_training = self.training
        self.eval()
        try:
            committed = self.check_committed(observation.committed)
            # RTC follows the previous chunk where the robot sent it (`sparc eval --delay`),
            # else the committed prefix alone (the real-time robot sends only that).
            previous = observation.previous if observation.previous is not None else committed
            if self.config.guidance == "rtc" and previous is not None:
                d = 0 if committed is None else len(committed)
                target = torch.from_numpy(np.asarray(previous, np.float32))
                actions = self.sample_guided(images, state, ids, target.to(self.device)[None],
                                             d, generator)[0]
            else:
                if committed is not None:
                    committed = torch.from_numpy(committed).to(self.device)[None]
                actions = self.sample(images, state, ids, generator, committed)[0]
        finally:
            self.train(was_training)
        return ActionChunk(
            actions=actions.cpu().numpy().astype(np.float32),
            obs_seq=observation.seq,
            timings={"infer_ms": (time.perf_counter() - t0) * 1e3},
        )
