"""`sparc compress` / `sparc decompress` through files, as a user runs them."""

from __future__ import annotations

import dataclasses
import re

import cv2
import numpy as np
import pytest

from codec.baselines.synthetic import synthetic_frame
from codec.cli_compress import parse_options
from sparc_stream.cli import main
from sparc_stream.wire import Frame, pack, unpack


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture
def image_file(tmp_path):
    rgb = synthetic_frame(64, 96)
    path = tmp_path / "in.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path, rgb


def _round_trip(tmp_path, image_file, codec, *options):
    src, rgb = image_file
    packed, out = tmp_path / f"{codec}.bin", tmp_path / f"{codec}.png"
    assert main(["compress", "--codec", codec, *options, str(src), str(packed)]) == 0
    assert main(["decompress", str(packed), str(out)]) == 0
    decoded = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return unpack(packed.read_bytes(), expect=Frame), rgb, decoded


@pytest.mark.parametrize("codec", ["raw", "png"])
def test_lossless_round_trip_through_files(tmp_path, image_file, codec):
    frame, rgb, decoded = _round_trip(tmp_path, image_file, codec)
    assert frame.codec == codec and (frame.height, frame.width) == (64, 96)
    assert np.array_equal(decoded, rgb)  # also proves RGB/BGR are not swapped


@pytest.mark.parametrize("codec", ["jpeg", "webp", "jp2", "h264", "h265"])
def test_lossy_round_trip_through_files(tmp_path, image_file, codec):
    frame, rgb, decoded = _round_trip(tmp_path, image_file, codec)
    assert frame.codec == codec and frame.refresh
    assert psnr(rgb, decoded) > 25
    # A channel swap would wreck the red ball and the blue-ish backdrop.
    assert psnr(rgb[..., ::-1], decoded) < psnr(rgb, decoded) - 5


def test_compress_prints_bytes_and_bpp(tmp_path, image_file, capsys):
    src, _ = image_file
    packed = tmp_path / "out.bin"
    assert main(["compress", "--codec", "webp", "-o", "quality=40", str(src), str(packed)]) == 0
    frame = unpack(packed.read_bytes(), expect=Frame)
    text = capsys.readouterr().out
    assert f"payload {len(frame.payload)} B" in text
    bpp = float(re.search(r"payload \d+ B \(([\d.]+) bpp\)", text).group(1))
    assert bpp == pytest.approx(len(frame.payload) * 8 / (64 * 96), abs=1e-4)
    assert f"file {packed.stat().st_size} B" in text


def test_options_reach_the_encoder(tmp_path, image_file):
    src, _ = image_file
    sizes = {}
    for q in (10, 90):
        packed = tmp_path / f"q{q}.bin"
        assert main(["compress", "--codec", "jpeg", "-o", f"quality={q}", str(src),
                     str(packed)]) == 0
        sizes[q] = len(unpack(packed.read_bytes(), expect=Frame).payload)
    assert sizes[10] < sizes[90]


def test_parse_options_types():
    assert parse_options(["quality=30", "rate=0.5", "preset=fast", "flag=true", "k=a=b"]) == {
        "quality": 30, "rate": 0.5, "preset": "fast", "flag": True, "k": "a=b"}
    assert parse_options(None) == {}


@pytest.mark.parametrize(("argv", "message"), [
    (["--codec", "nope"], "unknown codec 'nope'"),
    (["--codec", "jpeg", "-o", "quality"], "not of the form key=value"),
    (["--codec", "jpeg", "-o", "qualty=3"], "does not take options"),
    (["--codec", "jpeg", "-o", "quality=500"], "outside [1, 100]"),
    (["--codec", "h264"], "multiple of 2"),
])
def test_compress_errors_are_reported(tmp_path, capsys, argv, message):
    src = tmp_path / "odd.png"
    cv2.imwrite(str(src), cv2.cvtColor(synthetic_frame(63, 64), cv2.COLOR_RGB2BGR))
    out = tmp_path / "out.bin"
    assert main(["compress", *argv, str(src), str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_unreadable_image_is_reported(tmp_path, capsys):
    bad = tmp_path / "not.png"
    bad.write_bytes(b"hello")
    assert main(["compress", "--codec", "png", str(bad), str(tmp_path / "o.bin")]) == 2
    assert "not a readable image" in capsys.readouterr().err


@pytest.mark.parametrize(("damage", "message"), [
    ("truncated", "truncated"), ("garbage", "error:"), ("payload", "jpeg: 200 payload bytes"),
])
def test_decompress_rejects_damaged_files(tmp_path, image_file, capsys, damage, message):
    src, _ = image_file
    packed = tmp_path / "in.bin"
    assert main(["compress", "--codec", "jpeg", str(src), str(packed)]) == 0
    data = packed.read_bytes()
    if damage == "truncated":
        data = data[: len(data) - 40]
    elif damage == "garbage":
        data = np.random.default_rng(3).bytes(len(data))
    else:  # a well-formed file whose JPEG bitstream is cut short
        frame = unpack(data, expect=Frame)
        data = pack(dataclasses.replace(frame, payload=frame.payload[:200]))
    packed.write_bytes(data)
    out = tmp_path / "out.png"
    assert main(["decompress", str(packed), str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sparc decompress: error:") and message in err
    assert not out.exists()
