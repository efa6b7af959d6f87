"""One stream encoder per camera, built from the edge's config.

Learned codecs share one loaded model across the cameras (the memory lives in
each encoder, the weights do not change), and take the camera's index for
their camera embedding: its name where it is one of ``types.CAMERAS``, else
its position in ``--cameras`` (the server computes the same index).
"""

from __future__ import annotations

import inspect
import logging
from typing import Any

from codec.api import StreamEncoder
from codec.registry import _classes
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import EdgeConfig
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)


def camera_arg(camera: str, cameras: tuple[str, ...]) -> str | int:
    """What a learned codec's ``camera=`` gets for ``camera`` (see the module docstring)."""
    return camera if camera in CAMERAS else cameras.index(camera)


def codec_kwargs(factory: Any, codec: str, options: dict[str, Any], weights: str,
                 camera: str | int, shared_model: dict[str, Any]) -> dict[str, Any]:
    """Constructor arguments of one encoder (or decoder) of ``codec``; unknown options refused."""
    params = inspect.signature(factory).parameters
    unknown = sorted(set(options) - set(params) - {"model", "camera"})
    if unknown:
        takes = sorted(set(params) - {"model", "camera"})
        raise ConfigError(f"codec {codec!r} ({factory.__name__}) takes no option(s) {unknown}; "
                          f"it takes {takes or 'none'}")
    kwargs = dict(options)
    if "model" in params:
        if "model" not in shared_model:
            from codec.zoo import load  # torch: only for learned codecs

            shared_model["model"] = load(weights or getattr(factory, "codec_name", codec))
        kwargs["model"] = shared_model["model"]
    elif weights:
        raise ConfigError(f"codec {codec!r} has no weights; drop --codec-weights {weights!r}")
    if "camera" in params:
        kwargs["camera"] = camera
    return kwargs


def make_encoders(cfg: EdgeConfig) -> dict[str, StreamEncoder]:
    encoder_cls, _ = _classes(cfg.codec)
    shared: dict[str, Any] = {}
    encoders = {}
    for cam in cfg.cameras:
        kwargs = codec_kwargs(encoder_cls, cfg.codec, cfg.codec_options, cfg.codec_weights,
                              camera_arg(cam, cfg.cameras), shared)
        encoders[cam] = encoder_cls(**kwargs)
    enc = next(iter(encoders.values()))
    log.info("encoding %s with codec=%s model=%r weights=%s", list(cfg.cameras), enc.codec_id,
             enc.model_id, enc.weights_hash[:12] or "-")
    return encoders
