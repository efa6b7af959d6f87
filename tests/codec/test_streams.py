"""codec.streams: the one way edge, server, eval and demo open per-camera codec streams."""

from __future__ import annotations

import numpy as np
import pytest

from codec.api import UnknownCodec
from codec.baselines.synthetic import synthetic_frame
from codec.streams import (
    CodecOptionError,
    camera_arg,
    family,
    open_decoders,
    open_encoders,
    parse_spec,
    split_options,
)
from sparc_stream.config import ConfigError

CAMS = ("agentview", "robot0_eye_in_hand")


def test_each_side_refuses_the_options_its_constructor_lacks():
    encoders = open_encoders("jpeg", CAMS, {"quality": 30})
    assert set(encoders) == set(CAMS)
    assert encoders[CAMS[0]] is not encoders[CAMS[1]]  # one stream per camera
    with pytest.raises(CodecOptionError, match=r"takes no option\(s\) \['quality'\]"):
        open_decoders("jpeg", CAMS, {"quality": 30})
    with pytest.raises(ConfigError, match="has no weights"):  # a config error to the CLI
        open_encoders("jpeg", CAMS, weights="w.safetensors")
    with pytest.raises(UnknownCodec, match="webm"):
        open_encoders("webm", CAMS)


def test_a_spec_is_a_codec_name_and_yaml_options_of_one_ladder():
    assert parse_spec("h265:crf=40,preset=ultrafast") == ("h265", {"crf": 40,
                                                                   "preset": "ultrafast"})
    assert parse_spec("jpeg") == ("jpeg", {}) and parse_spec("none") == (None, {})
    with pytest.raises(CodecOptionError, match="no codec name"):
        parse_spec(":crf=3")
    with pytest.raises(CodecOptionError, match="'quality' is not key=value"):
        parse_spec("webp:quality")
    assert family(*parse_spec("sparc:weights=codec/zoo/sparc-temporal-q2.safetensors")) == \
        "sparc-temporal"
    assert family("hyperprior", {"weights": "hyperprior"}) == "hyperprior"
    assert family("h264", {"crf": 46}) == "h264" and family(None, {}) == "none"


def test_split_gives_each_side_its_own_options_and_refuses_the_rest():
    assert split_options("jpeg", {"quality": 50}) == ({"quality": 50}, {})
    assert split_options("sparc", {"mask_ratio": 0.5}) == ({"mask_ratio": 0.5},
                                                           {"mask_ratio": 0.5})
    with pytest.raises(CodecOptionError, match=r"\['qualty'\]; it takes \['quality'\]"):
        split_options("jpeg", {"quality": 50, "qualty": 50})


def test_learned_streams_share_one_model_and_decode_what_the_other_side_encoded():
    names = ("front", "wrist")  # not types.CAMERAS: the camera index is the position
    assert [camera_arg(c, names) for c in names] == [0, 1]
    assert camera_arg("sideview", ("agentview", "sideview")) == "sideview"
    encoders = open_encoders("hyperprior", names)
    decoders = open_decoders("hyperprior", names)
    assert encoders["front"].model is encoders["wrist"].model
    assert [encoders[c].camera for c in names] == [0, 1]
    state = np.zeros(9, np.float32)
    for i, cam in enumerate(names):
        image = synthetic_frame(128, 128, seed=i)
        frame = encoders[cam].encode(image, state)
        decoded = decoders[cam].decode(frame, state)
        assert decoded.shape == image.shape
        assert frame.weights_hash == decoders[cam].weights_hash != ""
