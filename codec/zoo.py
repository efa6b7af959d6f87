"""The model zoo: learned codecs by name, shipped as safetensors plus a JSON manifest.

``load("hyperprior")`` loads ``codec/zoo/hyperprior.safetensors`` with its manifest
``codec/zoo/hyperprior.json`` (config, how it was trained, what it scores); a
manifest holding only ``{"alias": NAME}`` (``sparc``: the default point of the
``sparc-q*`` ladder) loads that model instead. A path to a
``.safetensors`` file loads that file and the ``.json`` beside it. Either way the
weights must hash to the manifest's ``weights_hash``: a missing, mistyped or
tampered file is an error that names the path, never a model that "works" on
garbage. The fixed-seed untrained model (``trained: false`` in its manifest)
exists only through :func:`initial_model`, which tests call by name.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import threading
from dataclasses import dataclass, fields, replace

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from codec.api import CodecError
from codec.sparc import SPARC, SparcConfig

ZOO_DIR = pathlib.Path(__file__).parent / "zoo"
# The initial models: the default widths; the backbone row has no selector.
INITIAL = {
    "sparc": SparcConfig(),
    "hyperprior": SparcConfig(use_selector=False),
    "sparc-temporal": SparcConfig(temporal=True),
}
INIT_SEED = 0
TEMPORAL_PRIOR = "temporal-prior"  # a manifest's "kind": weights that only compose a codec
_INIT_LOCK = threading.Lock()


class ModelNotFound(CodecError):
    """No weights (or no manifest) where the name or path says."""


class WeightsMismatch(CodecError):
    """The weights do not hash to what their manifest records."""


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


def _finish(model: SPARC, manifest: dict, find_medians: bool = False) -> LoadedModel:
    """``model`` ready to code: its tables built around the medians its weights carry (an
    untrained model's are found here: ``find_medians``)."""
    model.eval()
    model.update(find_medians)
    sd = model.state_dict()
    return LoadedModel(model, manifest["model_id"], weights_hash(sd), manifest)


def initial_model(name: str) -> LoadedModel:
    """The fixed-seed, untrained model of ``name``: for tests, never a fallback."""
    cfg = INITIAL[name]
    # Seeding is global: serialize, or two threads building it at once differ.
    with _INIT_LOCK, torch.random.fork_rng():
        torch.manual_seed(INIT_SEED)
        model = SPARC(cfg)
    manifest = {"model_id": f"{name}-N{cfg.N}M{cfg.M}-init{INIT_SEED}", "config": cfg.to_dict(),
                "trained": False}
    return _finish(model, manifest, find_medians=True)


def weights_path(name_or_path: str) -> pathlib.Path:
    """A zoo name (``hyperprior``) is ``codec/zoo/<name>.safetensors``; a path is itself."""
    path = pathlib.Path(name_or_path)
    if path.suffix == ".safetensors":
        return path
    if len(path.parts) != 1 or not name_or_path.replace("_", "").replace("-", "").isalnum():
        raise ModelNotFound(f"codec weights {name_or_path!r}: neither a zoo name nor a "
                            ".safetensors file")
    return ZOO_DIR / f"{name_or_path}.safetensors"


def alias_of(name: str) -> str | None:
    """The zoo name a ``codec/zoo/<name>.json`` alias manifest points at, if it is one.

    ``sparc`` is the default point of the SPARC ladder (``sparc-q*``): an alias, so the
    default can move along the ladder without shipping the same weights twice."""
    target = (_manifest_of(name) or {}).get("alias")
    return str(target) if target else None


def _manifest_of(name: str) -> dict | None:
    manifest = ZOO_DIR / f"{name}.json"
    if pathlib.Path(name).suffix or not manifest.is_file():
        return None
    try:
        return json.loads(manifest.read_text())
    except ValueError as e:
        raise ModelNotFound(f"{manifest}: not a codec manifest ({e})") from e


def _read_weights(path: pathlib.Path) -> tuple[dict, dict]:
    """(state dict, manifest) of a .safetensors file whose hash its manifest records."""
    if not path.is_file():
        shipped = sorted(p.stem for p in ZOO_DIR.glob("*.safetensors"))
        raise ModelNotFound(f"no codec weights at {path} (shipped models: {shipped})")
    manifest_path = path.with_suffix(".json")
    if not manifest_path.is_file():
        raise ModelNotFound(f"{path} has no manifest {manifest_path.name} beside it")
    try:
        manifest = json.loads(manifest_path.read_text())
        manifest["config"], manifest["weights_hash"]  # noqa: B018 (both required)
    except (ValueError, KeyError, TypeError) as e:
        raise ModelNotFound(f"{manifest_path}: not a codec manifest ({e!r} missing or "
                            "malformed)") from e
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise ModelNotFound(f"{path}: not a safetensors file: {e}") from e
    actual = weights_hash(state)
    if actual != manifest["weights_hash"]:
        raise WeightsMismatch(f"{path}: weights hash {actual} differs from "
                              f"{manifest['weights_hash']!r} in {manifest_path.name}")
    return state, manifest


def _compose(name: str, manifest: dict, seen: tuple[str, ...]) -> LoadedModel:
    """A zoo model made of a shipped codec plus a shipped temporal prior (codec.temporal):
    ``{"compose": {"base": NAME, "temporal": NAME}}``, so no weights are shipped twice."""
    parts = manifest.get("compose") or {}
    if not isinstance(parts, dict) or set(parts) != {"base", "temporal"}:
        raise ModelNotFound(f"{name}: 'compose' must name a base and a temporal prior")
    base = load(parts["base"], (*seen, name))
    prior_state, prior_manifest = _read_weights(weights_path(parts["temporal"]))
    if prior_manifest.get("kind") != TEMPORAL_PRIOR:
        raise ModelNotFound(f"{name}: {parts['temporal']} is not a temporal prior")
    pc = prior_manifest["config"]
    if (pc.get("N"), pc.get("M")) != (base.model.cfg.N, base.model.cfg.M):
        raise CodecError(f"{name}: prior for N={pc.get('N')} M={pc.get('M')}, base "
                         f"{parts['base']} has N={base.model.cfg.N} M={base.model.cfg.M}")
    cfg = replace(base.model.cfg, temporal=True, temporal_width=int(pc["width"]))
    model = SPARC(cfg)
    model.load_state_dict(base.model.state_dict(), strict=False)
    model.temporal.load_state_dict(prior_state)
    loaded = _finish(model, {**base.manifest, **manifest, "config": cfg.to_dict(),
                             "base": base.manifest, "temporal": prior_manifest})
    expected = manifest.get("weights_hash")
    if expected and expected != loaded.weights_hash:
        raise WeightsMismatch(f"{name}: composed weights hash {loaded.weights_hash} differs "
                              f"from {expected!r} in its manifest")
    return loaded


def load(name_or_path: str = "sparc", _seen: tuple[str, ...] = ()) -> LoadedModel:
    if name_or_path in _seen:  # an alias or a composed model that leads back to itself
        raise ModelNotFound(f"zoo loop: {' -> '.join((*_seen, name_or_path))}")
    target = alias_of(name_or_path)
    if target is not None:
        return load(target, (*_seen, name_or_path))
    manifest = _manifest_of(name_or_path)
    if manifest is not None and "compose" in manifest:
        return _compose(name_or_path, manifest, _seen)
    path = weights_path(name_or_path)
    state, manifest = _read_weights(path)
    if manifest.get("kind") == TEMPORAL_PRIOR:
        composed = sorted(p.stem for p in ZOO_DIR.glob("*.json")
                          if (_manifest_of(p.stem) or {}).get("compose", {}).get("temporal")
                          == path.stem)
        raise ModelNotFound(f"{path} is a temporal prior, not a codec; load a model that "
                            f"composes it (shipped: {composed})")
    config = manifest["config"]
    model = SPARC(_config_from(config))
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


def save_temporal_prior(prior, path: pathlib.Path, manifest: dict) -> str:
    """Write a temporal prior's weights + manifest (composed with a codec by a zoo entry)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: v.detach().cpu().contiguous() for k, v in prior.state_dict().items()}
    save_file(sd, str(path))
    width = prior.y_net[0].out_channels
    manifest = {**manifest, "kind": TEMPORAL_PRIOR,
                "config": {"N": prior.N, "M": prior.M, "width": width},
                "weights_hash": weights_hash(sd)}
    path.with_suffix(".json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest["weights_hash"]


def save_composed(name: str, base: str, temporal: str, note: dict | None = None) -> str:
    """Write ``codec/zoo/<name>.json`` composing ``base`` with the prior ``temporal``."""
    manifest = {"compose": {"base": base, "temporal": temporal}, **(note or {})}
    probe = {**manifest}
    loaded = _compose(name, probe, ())
    manifest["model_id"] = (f"{loaded.manifest['base']['model_id']}"
                            f"-t{loaded.manifest['temporal']['weights_hash'][:8]}")
    manifest["weights_hash"] = loaded.weights_hash
    (ZOO_DIR / f"{name}.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return loaded.weights_hash
