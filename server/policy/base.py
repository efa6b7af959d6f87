"""The policy interface the server serves and the codec trains through.

A policy answers an :class:`~sparc_stream.types.Observation` with an
:class:`~sparc_stream.types.ActionChunk` (``infer``), and scores an expert
action chunk given images (``action_loss``): that loss is the action
distortion of the paper (§3, eq. 2), so it must be differentiable in the
images. Real VLAs (an openpi server, a LeRobot checkpoint) plug in behind the
same interface; only ``infer`` needs a network round trip for them.

Batch layout of ``action_loss`` (all torch tensors on the policy's device):

=================  =======================  ==========================================
key                shape / dtype            meaning
=================  =======================  ==========================================
``images``         (B, K, 3, H, W) float    cameras in ``policy.cameras`` order, [0, 1]
``state``          (B, STATE_DIM) float     raw robot state (the policy normalizes)
``instruction_ids`` (B, L) long             from ``policy.tokenize(instructions)``
``actions``        (B, chunk, ACTION_DIM)   raw expert action chunk
``action_mask``    (B, chunk) bool          optional; False past the episode end
=================  =======================  ==========================================

``instruction_ids`` may be replaced by ``instruction``: a list of B strings.
"""

from __future__ import annotations

import abc
import hashlib
from collections.abc import Mapping

import numpy as np
import torch

from sparc_stream.types import ActionChunk, Observation


class PolicyError(ValueError):
    """Base of every policy error; the text says what was wrong."""


class PolicyInputError(PolicyError):
    """An observation or batch has missing cameras, wrong shapes or wrong dtypes."""


class CheckpointError(PolicyError):
    """A checkpoint is missing, incomplete, or written by another model or format."""


class Policy(abc.ABC):
    """What the server needs from a policy, learned here or served elsewhere."""

    @property
    @abc.abstractmethod
    def model_id(self) -> str:
        """Stable identifier of the architecture (goes into wire headers)."""

    @property
    @abc.abstractmethod
    def weights_hash(self) -> str:
        """Hex digest of the weights, so two ends can refuse a model mismatch."""

    @property
    @abc.abstractmethod
    def chunk_size(self) -> int:
        """Number of future actions one ``infer`` returns."""

    @property
    @abc.abstractmethod
    def cameras(self) -> tuple[str, ...]:
        """Camera names the policy reads, in batch order."""

    @property
    @abc.abstractmethod
    def image_size(self) -> int:
        """Side of the square camera frames the policy was trained on."""

    @abc.abstractmethod
    def infer(self, observation: Observation) -> ActionChunk:
        """Answer one observation with a chunk of ``chunk_size`` actions."""

    @abc.abstractmethod
    def action_loss(self, batch: Mapping[str, object]) -> torch.Tensor:
        """Scalar training loss of the expert chunk; differentiable in ``batch['images']``."""


def tensors_hash(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes, in name order.

    Hashing the tensors rather than the file keeps the hash independent of the
    safetensors header (metadata, ordering), so a re-saved model keeps its id.
    """
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def check_observation(observation: Observation, cameras: tuple[str, ...], state_dim: int) -> None:
    """Refuse an observation a policy cannot read, naming what is wrong."""
    if not isinstance(observation, Observation):
        raise PolicyInputError(f"expected an Observation, got {type(observation).__name__}")
    missing = [c for c in cameras if c not in observation.images]
    if missing:
        raise PolicyInputError(
            f"observation lacks cameras {missing}; has {sorted(observation.images)}"
        )
    for cam in cameras:
        img = observation.images[cam]
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
            raise PolicyInputError(f"camera {cam!r}: expected a uint8 numpy array")
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] == 0 or img.shape[1] == 0:
            raise PolicyInputError(f"camera {cam!r}: expected HxWx3, got shape {img.shape}")
    sizes = {observation.images[c].shape for c in cameras}
    if len(sizes) != 1:
        raise PolicyInputError(f"cameras have different frame shapes: {sorted(sizes)}")
    state = np.asarray(observation.state)
    if state.shape != (state_dim,) or not np.all(np.isfinite(state)):
        raise PolicyInputError(
            f"expected a finite state of shape ({state_dim},), got shape {state.shape}"
        )
