"""The model zoo: learned codecs by name, shipped as safetensors plus a JSON manifest.

``load("sparc")`` loads ``codec/zoo/sparc.safetensors`` with its manifest
``codec/zoo/sparc.json`` (config, how it was trained, what it scores). A name with
no shipped weights falls back to a fixed-seed initial model, flagged
``trained: false`` in its manifest, so that every code path runs before training
has produced weights. A path to a ``.safetensors`` file loads that file and the
``.json`` beside it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import pathlib
import threading
from dataclasses import dataclass, fields

import torch
from safetensors.torch import load_file, save_file

from codec.api import CodecError
from codec.sparc import SPARC, SparcConfig

log = logging.getLogger(__name__)
ZOO_DIR = pathlib.Path(__file__).parent / "zoo"
# The initial models: the default widths; the backbone row has no selector.
INITIAL = {
    "sparc": SparcConfig(),
    "hyperprior": SparcConfig(use_selector=False),
}
INIT_SEED = 0
_INIT_LOCK = threading.Lock()


class ModelNotFound(CodecError):
    pass


@dataclass
class LoadedModel:
    model: SPARC
    model_id: str
    weights_hash: str
    manifest: dict


def weights_hash(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes in sorted order (16 hex digits on the wire)."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def _config_from(d: dict) -> SparcConfig:
    known = {f.name for f in fields(SparcConfig)}
    unknown = set(d) - known
    if unknown:
        raise CodecError(f"model config has unknown keys {sorted(unknown)}")
    return SparcConfig(**d)


def _finish(model: SPARC, manifest: dict) -> LoadedModel:
    model.eval()
    model.update()
    sd = model.state_dict()
    return LoadedModel(model, manifest["model_id"], weights_hash(sd), manifest)


def initial_model(name: str) -> LoadedModel:
    cfg = INITIAL[name]
    # Seeding is global: serialize, or two threads building it at once differ.
    with _INIT_LOCK, torch.random.fork_rng():
        torch.manual_seed(INIT_SEED)
        model = SPARC(cfg)
    manifest = {"model_id": f"{name}-N{cfg.N}M{cfg.M}-init{INIT_SEED}", "config": cfg.to_dict(),
                "trained": False}
    return _finish(model, manifest)


def load(name_or_path: str = "sparc") -> LoadedModel:
    path = pathlib.Path(name_or_path)
    if path.suffix != ".safetensors":
        path = ZOO_DIR / f"{name_or_path}.safetensors"
        if not path.exists():
            if name_or_path in INITIAL:
                log.warning("no shipped weights for %r: using the fixed-seed initial model",
                            name_or_path)
                return initial_model(name_or_path)
            raise ModelNotFound(
                f"no model {name_or_path!r} in {ZOO_DIR} (known: {sorted(INITIAL)})")
    if not path.exists():
        raise ModelNotFound(f"{path} does not exist")
    manifest_path = path.with_suffix(".json")
    if not manifest_path.exists():
        raise ModelNotFound(f"{path} has no manifest {manifest_path.name} beside it")
    manifest = json.loads(manifest_path.read_text())
    model = SPARC(_config_from(manifest["config"]))
    state = load_file(str(path))
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CodecError(f"{path}: missing {missing[:5]} unexpected {unexpected[:5]} tensors")
    return _finish(model, manifest)


def save(model: SPARC, path: pathlib.Path, manifest: dict) -> str:
    """Write weights + manifest; returns the weights hash (recorded in the manifest)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(sd, str(path))
    manifest = {**manifest, "config": model.cfg.to_dict(), "weights_hash": weights_hash(sd)}
    path.with_suffix(".json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest["weights_hash"]
