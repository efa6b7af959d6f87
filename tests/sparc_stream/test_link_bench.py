"""`sparc bench link` without running a cell: the grid, codec specs, bad options, resuming,
gathering and the thinnest-uplink verdict (the cells themselves: the slow test in
tests/integration/test_link_bench_e2e.py)."""

from __future__ import annotations

import argparse
import csv
import json

import pytest

from server import DEFAULT_POLICY
from sparc_stream import cli, link_bench
from sparc_stream.config import ConfigError
from sparc_stream.link_bench import Cell


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    link_bench.add_arguments(p)
    args = p.parse_args(list(argv))
    link_bench._resolve(args)
    return args


def record(args, cell: Cell, successes: int, p50: float = 300.0) -> dict:
    """A cell file as `measure` writes it, with the fields the summary reads."""
    n = args.episodes
    result = {"episodes": n, "successes": successes, "success_rate": successes / n,
              "wilson95": [0.0, 1.0], "seeds": link_bench.seeds(args), "steps": 150 * n,
              "stalls": 10, "timeouts": 0,
              "obs_to_action_ms": {"n": 40, "p50": p50, "p95": 2 * p50, "mean": p50},
              "link": {"up": {"bytes": 10_000, "kbit_s": 12.5, "queue_ms": None}},
              "frames": {"sent_by_edge": 90, "received_by_server": 88, "dropped": 2,
                         "overflow_on_link": 2, "lost_on_link": 0},
              "wall_s": 30.0}
    return {"key": link_bench.cell_key(args, cell), "cell": link_bench.asdict(cell),
            "family": link_bench.family(cell.codec), "shaper": {"rate": "relay"},
            "result": result}


def write(args, cell: Cell, rec: dict) -> None:
    path = link_bench.cell_path(args.out, cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rec))


def test_quick_is_four_codecs_at_one_mbit_with_their_lockstep_references(tmp_path):
    args = parse("--quick", "--out", str(tmp_path))
    cells = link_bench.grid(args)
    assert args.episodes == 3 and args.task == "lift"
    assert [c.codec for c in cells if c.run_mode == "lockstep"] == ["none", "jpeg", "h264",
                                                                     "sparc"]
    assert {(c.bandwidth_mbit, c.delay_ms, c.loss_pct) for c in cells
            if c.run_mode == "realtime"} == {(1.0, 100.0, 0.0)}
    assert len(cells) == 8
    full = parse("--no-reference", "--out", str(tmp_path))
    assert len(link_bench.grid(full)) == 5 * 3 * 2 * 2 and full.episodes == 10
    assert link_bench.queue_bytes(1.0, 2000) == 250_000


def test_codec_specs_become_daemon_flags():
    assert link_bench.daemon_codec("none") == ("raw", {}, "")
    assert link_bench.daemon_codec("sparc:weights=sparc-temporal-pq1-q1") == (
        "sparc", {}, "sparc-temporal-pq1-q1")
    assert link_bench.daemon_codec("h264:crf=30,preset=ultrafast") == (
        "h264", {"crf": "30", "preset": "ultrafast"}, "")
    with pytest.raises(ConfigError, match="unknown codec 'nope'"):
        link_bench.daemon_codec("nope")


@pytest.mark.parametrize("argv, says", [
    (["--bandwidth-mbit", "0"], "rates must be positive"),
    (["--loss-pct", "100"], "percentages in [0, 100)"),
    (["--delay-ms", "-1"], "must be non-negative"),
    (["--codec", "jpeg:bogus=1"], "takes no option(s) ['bogus']"),
    (["--episodes", "0"], "must be at least 1"),
])
def test_bad_options_are_one_error_line(tmp_path, caplog, argv, says):
    assert cli.main(["bench", "link", *argv, "--out", str(tmp_path)]) == 2
    assert says in caplog.text
    assert not (tmp_path / "cells").exists()


def test_a_cell_measured_with_the_same_key_is_kept_and_another_key_is_not(tmp_path):
    args = parse("--quick", "--out", str(tmp_path))
    cell = Cell("jpeg", "realtime", 1.0, 100.0, 0.0)
    write(args, cell, record(args, cell, 2))
    runner = link_bench._Runner(args, 1)
    assert runner(cell)["successes"] == 2 and runner.measured == 0  # no child started
    other = parse("--quick", "--seed", "7", "--out", str(tmp_path))
    assert link_bench.cell_key(other, cell) != link_bench.cell_key(args, cell)
    # the server's Euler steps: the shipped policy's (its manifest's) or those asked for;
    # the steps every cell had before the key held them keep those cells valid
    ten = parse("--quick", "--flow-steps", "10", "--out", str(tmp_path))
    three = parse("--quick", "--flow-steps", "3", "--out", str(tmp_path))
    assert "flow_steps" not in link_bench.cell_key(ten, cell)
    assert link_bench.cell_key(three, cell)["flow_steps"] == 3
    shipped = json.loads(DEFAULT_POLICY.with_suffix(".json").read_text())["config"]
    assert link_bench.cell_key(args, cell).get("flow_steps", 10) == shipped["flow_steps"]


def test_gather_only_writes_rows_csv_plot_and_the_thinnest_uplink(tmp_path, capsys):
    args = parse("--codec", "jpeg", "--codec", "none", "--bandwidth-mbit", "0.25", "1", "5",
                 "--delay-ms", "20", "--loss-pct", "0", "--episodes", "10",
                 "--out", str(tmp_path))
    wins = {("jpeg", 0.25): 6, ("jpeg", 1.0): 9, ("jpeg", 5.0): 10,
            ("none", 0.25): 0, ("none", 1.0): 2, ("none", 5.0): 9}
    for cell in link_bench.grid(args):
        k = 10 if cell.run_mode == "lockstep" else wins[(cell.codec, cell.bandwidth_mbit)]
        write(args, cell, record(args, cell, k))
    assert cli.main(["bench", "link", "--gather-only", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "link.json").read_text())
    assert len(summary["rows"]) == 8
    verdict = {t["codec"]: t for t in summary["thinnest"]}
    # within 5 points of 100 %: 95 % or more. jpeg 9/10 at 1 Mbit/s fails, so 5 Mbit/s.
    assert verdict["jpeg"]["thinnest_mbit"] == 5.0 and verdict["jpeg"]["widest_failing_mbit"] == 1
    assert verdict["none"]["thinnest_mbit"] is None
    assert verdict["none"]["widest_failing_mbit"] == 5.0
    with (tmp_path / "link.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(link_bench.ROW_FIELDS)
    assert {r["codec"] for r in rows} == {"jpeg", "none"} and rows[0]["seeds"].startswith("42 43")
    assert (tmp_path / "link.png").stat().st_size > 10_000
    assert "thinnest uplink within 5 points of lockstep (100 %): jpeg" in capsys.readouterr().out


def test_thinnest_needs_every_wider_rate_to_pass():
    rows = [{"codec": "c", "run_mode": "lockstep", "bandwidth_mbit": None, "delay_ms": 0.0,
             "loss_pct": 0.0, "success_rate": 0.8}]
    rows += [{"codec": "c", "run_mode": "realtime", "bandwidth_mbit": bw, "delay_ms": 20.0,
              "loss_pct": 0.0, "success_rate": rate}
             for bw, rate in ((0.1, 0.8), (0.5, 0.6), (1.0, 0.75), (2.0, 0.9))]
    (t,) = link_bench.thinnest(rows, within_points=5)
    assert t["thinnest_mbit"] == 1.0 and t["widest_failing_mbit"] == 0.5
    (t,) = link_bench.thinnest(rows[1:], within_points=5)
    assert t["thinnest_mbit"] is None and t["lockstep_success_rate"] is None


def test_bisect_measures_geometric_midpoints_down_to_the_thinnest_passing_rate(
        tmp_path, monkeypatch, capsys):
    # A stand-in for the daemons: real time keeps up from 0.7 Mbit/s on.
    def fake_measure(args, cell):
        rec = record(args, cell, 3 if cell.bandwidth_mbit is None or cell.bandwidth_mbit >= 0.7
                     else 0)
        del rec["key"]
        return rec

    monkeypatch.setattr(link_bench, "measure", fake_measure)
    assert cli.main(["bench", "link", "--codec", "jpeg", "--bandwidth-mbit", "0.25", "1", "5",
                     "--delay-ms", "20", "--loss-pct", "0", "--episodes", "3", "--bisect",
                     "--out", str(tmp_path)]) == 0
    rates = sorted(r["bandwidth_mbit"] for r in
                   json.loads((tmp_path / "link.json").read_text())["rows"]
                   if r["run_mode"] == "realtime")
    assert rates == [0.25, 0.5, 0.595, 0.707, 1.0, 5.0]
    (t,) = json.loads((tmp_path / "link.json").read_text())["thinnest"]
    assert t["thinnest_mbit"] == 0.707 and t["widest_failing_mbit"] == 0.595
    assert "jpeg at 20 ms, 0 % loss: 0.707 Mbit/s" in capsys.readouterr().out
