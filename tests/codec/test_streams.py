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


def _stream_pair(name: str, cams: tuple[str, ...]):
    return open_encoders(name, cams), open_decoders(name, cams)


@pytest.mark.parametrize("name", ["sparc-temporal-pq2-q1", "hyperprior"])
def test_one_batch_per_observation_writes_and_rebuilds_what_one_call_per_camera_does(name):
    """Batched transforms (edge and server) against the per-camera calls, three frames of
    three cameras: the same bytes (single-threaded, as the edge's analysis is then), the
    same pixels, the same stream state after each frame."""
    import torch

    from codec.streams import decode_cameras, encode_cameras

    cams = ("agentview", "robot0_eye_in_hand", "sideview")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        codec, weights = ("sparc", name) if name.startswith("sparc") else (name, "")
        pairs = [(open_encoders(codec, cams, weights=weights),
                  open_decoders(codec, cams, weights=weights)) for _ in range(2)]
        (enc_b, dec_b), (enc_1, dec_1) = pairs
        for t in range(3):
            state = np.full(9, 0.1 * t, np.float32)
            images = {c: synthetic_frame(128, 128, seed=10 * t + i) for i, c in enumerate(cams)}
            frames = encode_cameras(enc_b, images, state)
            singles = {c: enc_1[c].encode(images[c], state) for c in cams}
            assert all(frames[c].payload == singles[c].payload for c in cams)
            assert all(frames[c].state_checksum == singles[c].state_checksum for c in cams)
            assert frames[cams[0]].timings["batch"] == 3.0
            decoded = decode_cameras(dec_b, frames, state)
            for c in cams:
                assert np.array_equal(decoded[c], dec_1[c].decode(singles[c], state))
    finally:
        torch.set_num_threads(threads)


def test_a_bad_camera_in_a_batch_gets_its_own_error_and_the_others_go_through():
    import dataclasses

    from codec.api import CorruptPayload, InputError
    from codec.streams import decode_cameras, encode_cameras

    cams = ("agentview", "robot0_eye_in_hand", "sideview")
    encoders, decoders = _stream_pair("hyperprior", cams)
    state = np.zeros(9, np.float32)
    images = {c: synthetic_frame(128, 128, seed=i) for i, c in enumerate(cams)}
    images["sideview"] = images["sideview"][:, :100]  # not a multiple of 64
    frames = encode_cameras(encoders, images, state)
    assert isinstance(frames["sideview"], InputError)
    assert all(frames[c].seq == 0 for c in cams[:2])
    frames["agentview"] = dataclasses.replace(frames["agentview"],
                                              payload=frames["agentview"].payload[:-3] + b"xyz")
    del frames["sideview"]
    decoded = decode_cameras(decoders, frames, state)
    assert isinstance(decoded["agentview"], CorruptPayload)
    assert decoded["robot0_eye_in_hand"].shape == (128, 128, 3)
    assert decoders["robot0_eye_in_hand"]._last_seq == 0  # its stream moved on
    assert decoders["agentview"]._last_seq is None  # the bad one did not


def test_classical_codecs_go_camera_by_camera_with_errors_in_place():
    from codec.streams import decode_cameras, encode_cameras

    encoders, decoders = _stream_pair("jpeg", CAMS)
    images = {CAMS[0]: synthetic_frame(128, 128), CAMS[1]: np.zeros((4, 4), np.uint8)}
    frames = encode_cameras(encoders, images, None)
    assert isinstance(frames[CAMS[1]], Exception)
    decoded = decode_cameras(decoders, {CAMS[0]: frames[CAMS[0]]}, None)
    assert decoded[CAMS[0]].shape == (128, 128, 3)
