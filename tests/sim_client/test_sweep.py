"""`sparc bench sweep`: codec specs, families, and gathering finished cells (no sim)."""

from __future__ import annotations

import json

import pytest

from sim_client.evaluate import EvalError
from sim_client.sweep import family, gather, parse_codec, plot, slug


def test_codec_specs_parse_into_a_name_and_yaml_options():
    assert parse_codec("h264:crf=46,gop=8") == ("h264", {"crf": 46, "gop": 8})
    assert parse_codec("none") == (None, {})
    assert parse_codec("sparc:weights=codec/zoo/sparc-q2.safetensors") == (
        "sparc", {"weights": "codec/zoo/sparc-q2.safetensors"})
    with pytest.raises(EvalError):
        parse_codec(":crf=3")
    with pytest.raises(EvalError):
        parse_codec("jpeg:quality")


def test_ladder_points_share_a_family_and_settings_a_file_name():
    assert family("sparc:weights=codec/zoo/sparc-q1.safetensors") == "sparc"
    assert family("sparc:weights=codec/zoo/sparc-q3.safetensors") == "sparc"
    assert family("hyperprior") == "hyperprior"
    assert family("jpeg:quality=5") == "jpeg"
    assert slug("sparc:weights=codec/zoo/sparc-q1.safetensors") == \
        "sparc_weights=codec_zoo_sparc-q1.safetensors"


def test_finished_cells_are_gathered_and_plotted(tmp_path):
    for spec, k, bpp in (("jpeg:quality=5", 15, 0.57), ("h264:crf=46", 17, 0.032)):
        cell = tmp_path / slug(spec) / "pickplacecan.json"
        cell.parent.mkdir(parents=True)
        cell.write_text(json.dumps({"key": {}, "result": {
            "successes": k, "episodes": 20, "success_rate": k / 20, "wilson95": [0.5, 0.9],
            "mean_bpp": bpp, "mean_payload_bytes": 100.0, "wall_s": 1.0}}))
    rows = gather(tmp_path, ["jpeg:quality=5", "h264:crf=46", "webp:quality=1"],
                  ["pickplacecan", "lift"])
    assert [(r["codec"], r["successes"]) for r in rows] == [("jpeg:quality=5", 15),
                                                             ("h264:crf=46", 17)]
    plot(rows, tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").stat().st_size > 1000


def test_a_cell_knows_the_weights_it_was_measured_with():
    """`sparc` is an alias along its ladder: the cell key carries the codec's weights hash,
    so moving the alias re-measures its cells instead of keeping stale ones."""
    import argparse

    from codec.zoo import alias_of, load
    from sim_client.sweep import _cell_key, open_streams

    cams = ("agentview",)
    assert open_streams("none", cams) == (None, "")
    assert open_streams("jpeg:quality=5", cams)[1] == ""
    _, sparc_hash = open_streams("sparc", cams)
    assert sparc_hash == load(alias_of("sparc")).weights_hash
    args = argparse.Namespace(seed=42, episodes=30, execute=8, delay=0, committed="auto",
                              guidance="none", max_steps=0, slowdown=1.0, queue=False)
    assert _cell_key(args, "p", "sparc", sparc_hash) != _cell_key(args, "p", "sparc", "other")
    slowed = argparse.Namespace(**{**vars(args), "slowdown": 2.0})
    assert _cell_key(slowed, "p", "sparc", sparc_hash) != _cell_key(args, "p", "sparc",
                                                                     sparc_hash)
    # the policy's Euler steps: cells of the steps every cell had before the key kept them
    # stay valid, a policy sampling with others is measured again
    assert _cell_key(args, "p", "sparc", sparc_hash, 10) == _cell_key(args, "p", "sparc",
                                                                       sparc_hash)
    assert _cell_key(args, "p", "sparc", sparc_hash, 5) != _cell_key(args, "p", "sparc",
                                                                      sparc_hash, 10)


def test_a_protocol_the_policy_cannot_run_is_an_error_line(tmp_path, capsys):
    from sparc_stream.cli import main

    assert main(["bench", "sweep", "--codec", "none", "--task", "lift", "--delay", "12",
                 "--out", str(tmp_path)]) == 2
    assert "--delay 12 must be in [0, --execute 8]" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing measured, nothing written


def test_quick_fills_in_a_small_sweep_and_keeps_what_was_given():
    import argparse
    import pathlib

    from sim_client.sweep import QUICK_CODECS, add_arguments, apply_quick

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--quick"])
    apply_quick(args)
    assert (args.task, args.episodes, args.out) == ("lift", 3, pathlib.Path("runs/sweep_quick"))
    assert args.codec == list(QUICK_CODECS)
    args = parser.parse_args(["--quick", "--codec", "jpeg:quality=5", "--out", "x"])
    apply_quick(args)
    assert args.codec == ["jpeg:quality=5"] and args.out == pathlib.Path("x")


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.timeout(900)
def test_the_quick_sweep_runs_end_to_end_within_ten_minutes(tmp_path):
    import subprocess
    import sys
    import time

    from sim_client.sweep import QUICK_CODECS

    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "sparc_stream.cli", "bench", "sweep", "--quick",
                          "--workers", "2", "--out", str(tmp_path)], capture_output=True,
                         text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    assert time.monotonic() - t0 < 600
    summary = json.loads((tmp_path / "sweep.json").read_text())
    assert {r["codec"] for r in summary["rows"]} == set(QUICK_CODECS)
    assert all(r["episodes"] == 3 and r["task"] == "lift" for r in summary["rows"])
    assert summary["episodes_per_minute"] > 0
    assert (tmp_path / "sweep.png").stat().st_size > 0
