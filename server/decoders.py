"""One stream decoder per camera, built from the server's config.

The mirror of ``edge/encoders.py`` (the server may not import the edge): learned
codecs share one loaded model across the cameras and take the camera's index
(its name where it is one of ``types.CAMERAS``, else its position in
``--cameras``), as the edge computes it.
"""

from __future__ import annotations

import inspect
import logging
from typing import Any

from codec.api import StreamDecoder
from codec.registry import _classes
from sparc_stream.config import ConfigError
from sparc_stream.daemon_config import ServerConfig
from sparc_stream.types import CAMERAS

log = logging.getLogger(__name__)


def camera_arg(camera: str, cameras: tuple[str, ...]) -> str | int:
    return camera if camera in CAMERAS else cameras.index(camera)


def codec_kwargs(factory: Any, codec: str, options: dict[str, Any], weights: str,
                 camera: str | int, shared_model: dict[str, Any]) -> dict[str, Any]:
    """Constructor arguments of one decoder of ``codec``; options it does not take refused."""
    params = inspect.signature(factory).parameters
    unknown = sorted(set(options) - set(params) - {"model", "camera"})
    if unknown:
        takes = sorted(set(params) - {"model", "camera"})
        raise ConfigError(f"codec {codec!r} ({factory.__name__}) takes no option(s) {unknown}; "
                          f"it takes {takes or 'none'}")
    kwargs = dict(options)
    if "model" in params:
        if "model" not in shared_model:
            from codec.zoo import load

            shared_model["model"] = load(weights or getattr(factory, "codec_name", codec))
        kwargs["model"] = shared_model["model"]
    elif weights:
        raise ConfigError(f"codec {codec!r} has no weights; drop --codec-weights {weights!r}")
    if "camera" in params:
        kwargs["camera"] = camera
    return kwargs


def make_decoders(cfg: ServerConfig) -> dict[str, StreamDecoder]:
    _, decoder_cls = _classes(cfg.codec)
    shared: dict[str, Any] = {}
    decoders = {}
    for cam in cfg.cameras:
        kwargs = codec_kwargs(decoder_cls, cfg.codec, cfg.codec_options, cfg.codec_weights,
                              camera_arg(cam, cfg.cameras), shared)
        decoders[cam] = decoder_cls(**kwargs)
    dec = next(iter(decoders.values()))
    log.info("decoding %s with codec=%s model=%r weights=%s", list(cfg.cameras), dec.codec_id,
             dec.model_id, dec.weights_hash[:12] or "-")
    return decoders
