"""The one way to open the codec streams of a set of cameras.

``open_encoders("hyperprior", cameras)`` gives one stream encoder per camera, as
the edge holds them; ``open_decoders`` the server's mirror of it. Every tool that
encodes or decodes camera streams (edge, server, `sparc eval`, `sparc demo`) opens
them here, so both ends build them the same way:

* an option the side's constructor does not take is refused
  (:class:`CodecOptionError`, which the CLI reports as a configuration error);
  :func:`split_options` splits one set of options between the two sides, refusing
  those neither takes (a JPEG decoder has no ``quality``);
* learned codecs load their weights once per call (``weights``: a ``.safetensors``
  path, empty for the shipped zoo model) and share them across the cameras: the
  memory lives in each stream, the weights never change;
* a learned codec's camera embedding is picked by :func:`camera_arg`, which both
  ends compute the same way.

A codec setting on a command line (`sparc bench sweep --codec`, `sparc eval-codec
--codec`) is a spec, ``NAME[:K=V,...]``, read by :func:`parse_spec`; :func:`family`
names the rate ladder a setting is a point of.
"""

from __future__ import annotations

import inspect
import logging
import pathlib
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
import yaml

from codec.api import CodecError, StreamDecoder, StreamEncoder, outcome
from codec.registry import _classes
from sparc_stream.config import ConfigError
from sparc_stream.types import CAMERAS
from sparc_stream.wire import Frame

log = logging.getLogger(__name__)

# Constructor parameters the streams fill in themselves, never options.
_FILLED = frozenset({"model", "camera"})


class CodecOptionError(CodecError, ConfigError):
    """A codec option or weights file that the codec does not take."""


def parse_options(items: Iterable[str]) -> dict[str, Any]:
    """``["quality=50", "preset=ultrafast"]`` -> ``{"quality": 50, "preset": "ultrafast"}``:
    values are YAML scalars, ``-`` in a key reads as ``_``."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CodecOptionError(f"option {item!r} is not key=value")
        options[key.replace("-", "_")] = yaml.safe_load(value)
    return options


def parse_spec(spec: str) -> tuple[str | None, dict[str, Any]]:
    """``"h264:crf=46,gop=8"`` -> ``("h264", {"crf": 46, "gop": 8})``; ``"none"``: no codec
    (frames untouched). A learned codec's model is ``weights=ZOO_NAME_OR_PATH``."""
    name, _, rest = spec.partition(":")
    if not name:
        raise CodecOptionError("no codec name before ':'")
    options = parse_options(kv for kv in rest.split(",") if kv)
    return (None if name == "none" else name), options


def family(name: str | None, options: Mapping[str, Any]) -> str:
    """The rate ladder a setting is a point of: a learned codec's zoo model less its rung
    (``sparc-pq1-q1`` -> ``sparc-pq1``, ``sparc-temporal-pq1-q2`` ->
    ``sparc-temporal-pq1``), else the codec's name (``jpeg``; ``none`` for no codec)."""
    weights = str(options.get("weights", ""))
    if weights:
        return re.sub(r"-q\d+$", "", pathlib.Path(weights).stem)
    return name or "none"


def camera_arg(camera: str, cameras: tuple[str, ...]) -> str | int:
    """A learned codec's ``camera=``: the name where it is one of ``types.CAMERAS``, else its
    position in ``cameras`` (so a deployment may name its cameras as it likes)."""
    return camera if camera in CAMERAS else cameras.index(camera)


def _params(factory: Callable[..., Any]) -> tuple[set[str], bool]:
    """The keyword options ``factory`` takes, and whether it takes any (``**kwargs``)."""
    params = inspect.signature(factory).parameters
    anything = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    return set(params) - _FILLED, anything


def _takes(factory: Callable[..., Any], name: str) -> bool:
    return name in inspect.signature(factory).parameters


def split_options(name: str, options: Mapping[str, Any]) -> tuple[dict, dict]:
    """(encoder options, decoder options) of codec ``name``: each side gets those its
    constructor takes; an option that neither side takes is refused."""
    sides = [_params(cls) for cls in _classes(name)]
    unknown = sorted(k for k in options if not any(k in p or any_ for p, any_ in sides))
    if unknown:
        takes = sorted(sides[0][0] | sides[1][0])
        raise CodecOptionError(f"codec {name!r} takes no option(s) {unknown}; "
                               f"it takes {takes or 'none'}")
    enc, dec = ({k: v for k, v in options.items() if k in p or any_} for p, any_ in sides)
    return enc, dec


def _open(factory: Callable[..., Any], name: str, cameras: Iterable[str],
          options: Mapping[str, Any], weights: str) -> dict[str, Any]:
    cameras = tuple(cameras)
    if not cameras:
        raise CodecOptionError(f"codec {name!r}: no cameras to open streams for")
    known, anything = _params(factory)
    unknown = sorted(set(options) - known) if not anything else []
    if unknown:
        raise CodecOptionError(f"codec {name!r} ({factory.__name__}) takes no option(s) "
                               f"{unknown}; it takes {sorted(known) or 'none'}")
    shared = dict(options)
    if _takes(factory, "model"):
        from codec.zoo import load  # torch: only for learned codecs

        shared["model"] = load(weights or getattr(factory, "codec_name", name))
    elif weights:
        raise CodecOptionError(f"codec {name!r} has no weights; drop the weights {weights!r}")
    per_camera = _takes(factory, "camera")
    streams = {cam: factory(**shared, **({"camera": camera_arg(cam, cameras)} if per_camera
                                         else {}))
               for cam in cameras}
    first = next(iter(streams.values()))
    log.info("%s for %s: codec=%s model=%r weights=%s", factory.__name__, list(cameras),
             first.codec_id, first.model_id, first.weights_hash[:12] or "-")
    return streams


def open_encoders(name: str, cameras: Iterable[str], options: Mapping[str, Any] | None = None,
                  weights: str = "") -> dict[str, StreamEncoder]:
    """One stream encoder of codec ``name`` per camera; options the encoder lacks refused."""
    return _open(_classes(name)[0], name, cameras, options or {}, weights)


def open_decoders(name: str, cameras: Iterable[str], options: Mapping[str, Any] | None = None,
                  weights: str = "") -> dict[str, StreamDecoder]:
    """One stream decoder of codec ``name`` per camera; options the decoder lacks refused."""
    return _open(_classes(name)[1], name, cameras, options or {}, weights)


def _batchable(streams: list) -> bool:
    """Learned streams sharing one model (as `_open` builds them) batch their transforms."""
    from codec.learned import SparcDecoder, SparcEncoder  # torch: only for learned codecs

    return (len(streams) > 1 and all(isinstance(s, (SparcEncoder, SparcDecoder))
                                     for s in streams)
            and len({id(s.model) for s in streams}) == 1)


def encode_cameras(encoders: Mapping[str, StreamEncoder], images: Mapping[str, np.ndarray],
                   state: np.ndarray | None) -> dict[str, Frame | Exception]:
    """The frames of one observation's cameras (``images``' keys), each camera's error in
    its place: learned streams go through one batch of the analysis transforms
    (:func:`codec.learned.encode_batch`), any other codec one camera at a time."""
    return _per_observation(encoders, images, state, "encode_batch", "encode")


def decode_cameras(decoders: Mapping[str, StreamDecoder], frames: Mapping[str, Frame],
                   state: np.ndarray | None) -> dict[str, np.ndarray | Exception]:
    """The images of one observation's frames, each camera's error in its place: learned
    streams synthesize as one batch (:func:`codec.learned.decode_batch`)."""
    return _per_observation(decoders, frames, state, "decode_batch", "decode")


def _per_observation(streams: Mapping[str, Any], items: Mapping[str, Any],
                     state: np.ndarray | None, batch: str, method: str) -> dict[str, Any]:
    cams = list(items)
    chosen = [streams[c] for c in cams]
    if _batchable(chosen):
        from codec import learned

        out = getattr(learned, batch)(chosen, [items[c] for c in cams], state)
        return dict(zip(cams, out, strict=True))
    return {c: outcome(getattr(streams[c], method), items[c], state) for c in cams}
