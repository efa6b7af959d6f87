"""Policy checkpoints: safetensors weights plus a JSON sidecar, never pickle.

A checkpoint ``<stem>`` is
  ``<stem>.safetensors``        the serving weights (normalization stats are buffers in it),
  ``<stem>.json``               format, model id, config, normalization, weights hash, extras,
  ``<stem>.train.safetensors``  optional: raw weights and optimizer state for resuming.
The JSON is written last (after an atomic rename of each file), so a checkpoint
with a sidecar is complete even if training was killed while saving.
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save

from server.policy.base import CheckpointError, tensors_hash
from server.policy.flow import MODEL_ID, FlowPolicy, FlowPolicyConfig

log = logging.getLogger(__name__)

FORMAT = "sparc-policy-checkpoint/1"
_STEP = re.compile(r"^ckpt_(\d+)\.json$")


def canonical_header(data: bytes) -> bytes:
    """safetensors bytes with the JSON header's keys sorted.

    The library writes ``__metadata__`` in its hash map's order, which changes from
    process to process: two saves of the same tensors differed in the header alone.
    Offsets in the header count from the end of the header, so rewriting it is safe.
    """
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header to 8 bytes with spaces
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def _atomic_save(tensors: Mapping[str, torch.Tensor], path: pathlib.Path,
                 metadata: dict[str, str] | None = None) -> None:
    tmp = path.with_name(path.name + ".tmp")
    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata=metadata)
    tmp.write_bytes(canonical_header(data))
    os.replace(tmp, path)


def holds(path: pathlib.Path, weights_hash: str, metadata: dict[str, str]) -> bool:
    """Whether ``path`` already holds exactly these tensors (by hash) and metadata."""
    if not path.exists():
        return False
    try:
        with safe_open(str(path), framework="pt") as f:
            if f.metadata() != metadata:
                return False
        return tensors_hash(load_file(str(path))) == weights_hash
    except (SafetensorError, OSError, ValueError):
        return False  # unreadable: rewrite it


def _atomic_write_json(data: Mapping[str, Any], path: pathlib.Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def sidecar_of(path: pathlib.Path) -> pathlib.Path:
    return path.with_suffix(".json")


def policy_record(policy: FlowPolicy) -> dict[str, Any]:
    """What a sidecar says about the model itself (the rest is the caller's extras)."""
    return {
        "format": FORMAT,
        "model_id": policy.model_id,
        "weights_hash": policy.weights_hash,
        "config": policy.config.to_dict(),
        "normalization": {
            "state_mean": policy.state_norm.mean.tolist(),
            "state_std": policy.state_norm.std.tolist(),
            "action_mean": policy.action_norm.mean.tolist(),
            "action_std": policy.action_norm.std.tolist(),
        },
    }


def save_policy(policy: FlowPolicy, path: pathlib.Path, extra: Mapping[str, Any] | None = None,
                train_state: Mapping[str, torch.Tensor] | None = None) -> pathlib.Path:
    """Write ``path`` (.safetensors), optional ``<stem>.train.safetensors`` and the sidecar."""
    path = pathlib.Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"policy weights go to a .safetensors file, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"format": FORMAT, "model_id": MODEL_ID}
    # Unchanged weights keep their file, byte for byte (and its mtime): re-exporting a
    # policy with a new eval report touches the manifest only.
    if holds(path, policy.weights_hash, metadata):
        log.info("%s already holds weights %s; left as it is", path, policy.weights_hash[:12])
    else:
        _atomic_save(policy.state_dict(), path, metadata=metadata)
    if train_state is not None:
        _atomic_save(train_state, train_state_path(path))
    record = policy_record(policy)
    record.update(extra or {})
    _atomic_write_json(record, sidecar_of(path))
    return path


def train_state_path(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(path.stem + ".train.safetensors")


def read_sidecar(path: pathlib.Path) -> dict[str, Any]:
    side = sidecar_of(pathlib.Path(path))
    if not side.exists():
        raise CheckpointError(f"{path}: no sidecar {side.name} beside it")
    try:
        record = json.loads(side.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{side}: not valid JSON ({e})") from e
    if record.get("format") != FORMAT:
        raise CheckpointError(f"{side}: format {record.get('format')!r}, expected {FORMAT!r}")
    if record.get("model_id") != MODEL_ID:
        raise CheckpointError(f"{side}: model {record.get('model_id')!r}, this build reads "
                              f"{MODEL_ID!r}")
    return record


def checkpoints(directory: pathlib.Path) -> list[tuple[int, pathlib.Path]]:
    """Complete ``ckpt_<step>`` checkpoints in a directory, by step."""
    found = []
    for side in pathlib.Path(directory).glob("ckpt_*.json"):
        m = _STEP.match(side.name)
        weights = side.with_suffix(".safetensors")
        if m and weights.exists():
            found.append((int(m.group(1)), weights))
    return sorted(found)


def resolve(path: pathlib.Path) -> pathlib.Path:
    """A weights file, its sidecar, or a run directory (its latest checkpoint)."""
    path = pathlib.Path(path)
    if path.is_dir():
        found = checkpoints(path)
        if not found:
            raise CheckpointError(f"{path}: no complete ckpt_<step> checkpoint in it")
        return found[-1][1]
    if path.suffix == ".json":
        path = path.with_suffix(".safetensors")
    if not path.exists():
        raise CheckpointError(f"{path}: no such policy checkpoint")
    return path


def load_policy(path: pathlib.Path, device: str | torch.device = "cpu") -> FlowPolicy:
    """Load a policy for serving (eval mode), checking its weights against the sidecar hash."""
    path = resolve(path)
    record = read_sidecar(path)
    try:
        config = FlowPolicyConfig.from_dict(record["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{sidecar_of(path)}: bad policy config ({e})") from e
    policy = FlowPolicy(config)
    tensors = load_file(str(path))
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the config ({e})") from e
    expected = record.get("weights_hash")
    if expected != tensors_hash(policy.state_dict()):
        raise CheckpointError(f"{path}: weights hash differs from the sidecar's {expected!r}")
    log.info("loaded policy %s (%s, weights %s)", path, MODEL_ID, expected[:12])
    return policy.to(device).eval()
