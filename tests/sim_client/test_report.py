"""`sparc report`: every number in docs/RESULTS.md's tables traces back to a JSON file.

The check reads the generated markdown itself: each table row's numbers (floats, ints,
both sides of 27/30) must be the text of a figure of that row, and each figure is read
again here from its file at its path (or recomputed from such figures) and formatted.
A number typed into a table, or a figure whose value is not what its file says, fails.
"""

from __future__ import annotations

import json
import math
import pathlib
import re

import pytest

from codec.streams import family
from sim_client.evaluate import wilson_interval
from sim_client.report import Figure, Report, render_cell
from sparc_stream.cli import main

RESULTS = pathlib.Path(__file__).resolve().parents[2] / "results"
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")

# Computed figures, recomputed here without the report's own table of operations.
RECOMPUTE = {
    "ratio": lambda a, b: a / b,
    "mean": lambda *v: math.fsum(v) / len(v),
    "wilson_lo": lambda k, n: wilson_interval(k, n)[0],
    "wilson_hi": lambda k, n: wilson_interval(k, n)[1],
    "family": lambda model: family("sparc", {"weights": model}),
}


def traced(root: pathlib.Path, fig: Figure):
    """The value ``fig`` stands for, from the files under ``root``; fails where ``fig``
    says otherwise or shows it wrongly."""
    if fig.op:
        expected = RECOMPUTE[fig.op](*(traced(root, f) for f in fig.inputs))
    else:
        data = json.loads((root / fig.source).read_text())
        if not fig.path:  # the file's own name
            expected = pathlib.PurePosixPath(fig.source).name
        for key in fig.path:
            data = data[key]
        expected = data if fig.path else expected
    if isinstance(expected, str):
        assert fig.value == expected, (fig, expected)
    elif isinstance(expected, bool):  # a flag: shown as yes or no
        assert fig.value is expected and fig.text == ("yes" if expected else "no"), fig
    else:
        assert fig.value == pytest.approx(expected, rel=1e-12), (fig, expected)
        shown = expected * fig.scale if fig.scale != 1 else expected
        assert fig.text == format(shown, fig.fmt), (fig, expected)
    return expected


def markdown_tables(text: str) -> list[list[list[str]]]:
    """Body rows (cells) of each markdown table in ``text``: header and rule left out."""
    tables, block = [], []
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            block.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif block:
            tables.append(block[2:])
            block = []
    return tables


def assert_traced(report: Report, text: str, root: pathlib.Path) -> int:
    """Every number in every table row of ``text`` is a traced figure of that row;
    returns how many numbers were checked."""
    parsed = markdown_tables(text)
    assert len(parsed) == len(report.tables)
    checked = 0
    for rows, table in zip(parsed, report.tables, strict=True):
        assert len(rows) == len(table.rows)
        for i, cells in enumerate(rows):
            figures = table.figures(i)
            for fig in figures:
                traced(root, fig)
            labels = sorted({f.text for f in figures if isinstance(f.value, str) and f.text},
                            key=len, reverse=True)  # an empty label would split every cell
            numbers = {f.text for f in figures if not isinstance(f.value, str)}
            for cell in cells:
                for label in labels:  # names from the files (h264:crf=46) are not figures
                    cell = cell.replace(label, " ")
                for token in NUMBER.findall(cell):
                    assert token in numbers, f"{token!r} in row {cells} is in no JSON file"
                    checked += 1
    return checked


def test_every_number_of_the_committed_report_comes_from_a_json_file(tmp_path):
    report = Report(RESULTS, "results").build()
    text = report.write(tmp_path / "RESULTS.md", tmp_path / "results")
    assert report.problems == []
    assert assert_traced(report, text, RESULTS) > 400
    for title in ("Closed-loop success against bpp", "bpp to reach 95% of raw-image success",
                  "Codec latency per component", "Real time against lockstep",
                  "Offline rate-distortion", "SPARC ablations (paper App. B)",
                  "Backbone ladder: held-out curve against training steps", "Scripted experts",
                  "Constrained uplinks (`sparc bench link`)", "Sweep speed (`sparc bench sweep`)"):
        assert f"## {title}" in text
    assert "not measured" not in text
    assert "results/sweep_shipped/sweep.json" in text
    # demo cells of one codec model with two weights (before and after a retrain) say which
    assert "| d4cba0388aefb167 |" in text and "| d2c76d2c7fd0a2df |" in text
    # bench_codec.json carries no argv: its command comes from results/README.md's table
    assert "sparc bench codec --frames data/demos_lift.hdf5" in text
    plots = sorted(p.name for p in (tmp_path / "results").iterdir())
    assert plots == ["backbone_curve.png", "realtime_methods.png", "success_vs_bpp_lift.png",
                     "success_vs_bpp_pickplacecan.png", "success_vs_bpp_stack.png"]
    assert "](results/realtime_methods.png)" in text
    assert "](results/success_vs_bpp_lift.png)" in text
    assert "](results/backbone_curve.png)" in text


def test_the_check_fails_on_a_typed_or_a_misread_figure():
    with pytest.raises(ValueError, match="typed figure"):
        render_cell(("27", "/30"))
    misread = Figure(0.5, ".3f", source="eval_raw.json", path=("tasks", "lift", "success_rate"))
    with pytest.raises(AssertionError):
        traced(RESULTS, misread)
    wrongly_shown = Figure(0.94, ".1f", source="eval_raw.json",
                           path=("tasks", "pickplacecan", "success_rate"))
    assert traced(RESULTS, wrongly_shown) == 0.94  # 0.9 shown: right at one decimal
    assert traced(RESULTS, Figure(47, source="eval_raw.json",
                                  path=("tasks", "pickplacecan", "successes"))) == 47


def _demo_run(task, extra_ms, k, reanchor=True, guidance="none", policy="p" * 64):
    run = {"summary": {"successes": k, "episodes": 30}, "guidance": guidance,
           "codec": {"weights_hash": "c" * 64},
           "sim": {"task": task, "run_mode": "realtime", "extra_latency_ms": extra_ms,
                   "reanchor": reanchor, "look_before_grip": reanchor, "max_in_flight": 1}}
    return run if policy is None else {**run, "policy_weights": policy}


def test_the_real_time_plot_draws_one_line_per_policy_codec_and_robot_method(tmp_path):
    root = tmp_path / "results"
    _write(root / "realtime" / "a0.json", _demo_run("stack", 0.0, 29))
    _write(root / "realtime" / "a400.json", _demo_run("stack", 400.0, 25))
    _write(root / "realtime" / "a400_repeat.json", _demo_run("stack", 400.0, 27))
    _write(root / "realtime" / "n0.json", _demo_run("stack", 0.0, 4, reanchor=False))
    _write(root / "realtime" / "r0.json", _demo_run("stack", 0.0, 8, False, "rtc"))
    _write(root / "realtime" / "old.json", _demo_run("stack", 0.0, 3, policy=None))
    _write(root / "demo_lockstep.json", {**_demo_run("lift", 0.0, 30),
                                         "sim": {"task": "lift", "run_mode": "lockstep"}})
    report = Report(root).build()
    cells = report.realtime_cells()
    tail = " (policy pppppppp, codec cccccccc)"
    assert cells == {
        ("stack", "re-anchored, looks before gripping, 1 in flight" + tail):
            {0.0: [29, 30], 400.0: [52, 60]},  # a repeat pools with its cell
        ("stack", "chunks as they come, 1 in flight" + tail): {0.0: [4, 30]},
        ("stack", "chunks as they come, RTC guidance, 1 in flight" + tail): {0.0: [8, 30]}}
    text = report.write(tmp_path / "RESULTS.md", tmp_path / "plots")
    assert (tmp_path / "plots" / "realtime_methods.png").stat().st_size > 0
    assert "](plots/realtime_methods.png)" in text
    # a run without the served policy's hash is a table row, not a line of the plot
    assert "| old.json |" in text and "| demo_lockstep.json |" in text


def _write(path: pathlib.Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data if isinstance(data, str) else json.dumps(data))


def test_new_rd_format_per_task_and_computed_intervals_trace(tmp_path):
    root = tmp_path / "results"
    _write(root / "eval_raw.json", {"weights_hash": "abc", "codec": None, "argv": ["sparc"],
                                    "tasks": {"lift": {"successes": 9, "episodes": 10,
                                                       "success_rate": 0.9}}})
    _write(root / "sweep_x" / "sweep.json", {"policy": "p", "policy_weights_hash": "abc",
                                             "rows": [
        {"codec": "jpeg:quality=5", "family": "jpeg", "task": "lift", "successes": 9,
         "episodes": 10, "success_rate": 0.9, "mean_bpp": 0.31},
        {"codec": "sparc:weights=sparc-q1", "family": "sparc", "task": "lift",
         "successes": 8, "episodes": 10, "success_rate": 0.8, "mean_bpp": 0.05},
        {"codec": "sparc", "family": "sparc", "task": "lift", "successes": 10,
         "episodes": 10, "success_rate": 1.0, "mean_bpp": 0.09},
        {"codec": "sparc:weights=sparc-temporal-q2", "family": "sparc-temporal",
         "task": "lift", "successes": 9, "episodes": 10, "success_rate": 0.9,
         "mean_bpp": 0.045}]})
    per_task = {"lift": {"observations": 3, "bpp": 0.4, "psnr": 30.1,
                         "action_distortion": 0.002, "chunk_mse": 0.001}}
    _write(root / "rd" / "rd.json", {"argv": ["sparc", "eval-codec"], "models": [
        {"label": "jpeg:quality=5", "codec": "jpeg", "family": "jpeg", "learned": False,
         "model_id": "jpeg", "mask_ratio_per_camera": None, "observations": 3, "bpp": 0.4,
         "psnr": 30.1, "action_distortion": 0.002, "chunk_mse": 0.001, "per_task": per_task},
        {"label": "sparc-q3", "family": "sparc", "model_id": "sparc-x", "bpp": 0.08,
         "mask_ratio_per_camera": {"a": 0.7, "b": 0.8}, "psnr_per_camera": {"a": 20, "b": 22},
         "per_task": {"lift": {"bpp": 0.08}}}]})
    report = Report(root, "results").build()
    text = report.write(tmp_path / "docs" / "RESULTS.md", tmp_path / "docs" / "results")
    assert report.problems == []
    assert assert_traced(report, text, root) > 20
    ops = {f.op for t in report.tables for i in range(len(t.rows)) for f in t.figures(i)}
    assert {"wilson_lo", "wilson_hi", "ratio", "mean"} <= ops
    assert "| lift | jpeg:quality=5 | 0.4000 | 30.10 | – | +0.0020 | 0.00100 | 3 |" in text
    # 0.95 x 0.9: sparc reaches it at 0.09 (sparc-q1's 0.8 does not), sparc-temporal at
    # 0.045, the best SPARC family and so the reference; jpeg needs 6.89x that
    assert "| sparc-temporal | 0.0450 (1.00×, `sparc:weights=sparc-temporal-q2`) |" in text
    assert "| sparc | 0.0900 (2.00×, `sparc`) |" in text
    assert "| jpeg | 0.3100 (6.89×, `jpeg:quality=5`) |" in text
    assert "not measured" in text  # no bench, demos, rtc, experts here: said, not raised


def _link_row(codec, family, mode, mbit, k, p50):
    return {"codec": codec, "family": family, "run_mode": mode, "bandwidth_mbit": mbit,
            "delay_ms": 0.0 if mode == "lockstep" else 100.0, "loss_pct": 0.0, "episodes": 10,
            "successes": k, "success_rate": k / 10, "wilson_lo": 0.5, "wilson_hi": 1.0,
            "obs_to_action_p50_ms": p50, "obs_to_action_p95_ms": p50 * 1.5, "stalls": 3,
            "steps": 400, "up_kbit_s": 12.5, "frames_sent": 90, "frames_received": 88,
            "frames_dropped": 2}


def test_link_section_gives_each_codecs_thinnest_uplink_against_sparcs(tmp_path):
    root = tmp_path / "results"
    rows = [_link_row("jpeg:quality=1", "jpeg", "lockstep", None, 10, 90.0),
            _link_row("jpeg:quality=1", "jpeg", "realtime", 0.2, 10, 300.0),
            _link_row("sparc", "sparc", "lockstep", None, 10, 80.0),
            _link_row("sparc", "sparc", "realtime", 0.04, 10, 400.0),
            _link_row("none", "none", "lockstep", None, 10, 70.0),
            _link_row("none", "none", "realtime", 5.0, 2, 3000.0)]
    thinnest = [{"codec": "jpeg:quality=1", "delay_ms": 100.0, "loss_pct": 0.0,
                 "lockstep_success_rate": 1.0, "thinnest_mbit": 0.2, "widest_failing_mbit": 0.1},
                {"codec": "none", "delay_ms": 100.0, "loss_pct": 0.0,
                 "lockstep_success_rate": 1.0, "thinnest_mbit": None,
                 "widest_failing_mbit": 5.0},
                {"codec": "sparc", "delay_ms": 100.0, "loss_pct": 0.0,
                 "lockstep_success_rate": 1.0, "thinnest_mbit": 0.04,
                 "widest_failing_mbit": 0.02}]
    _write(root / "link" / "link.json", {"argv": ["sparc", "bench", "link"], "shaper": "relay",
                                         "within_points": 5.0, "rows": rows,
                                         "thinnest": thinnest})
    report = Report(root, "results").build()
    text = report.write(tmp_path / "docs" / "RESULTS.md", tmp_path / "docs" / "results")
    assert report.problems == []
    assert assert_traced(report, text, root) > 50
    assert "## Constrained uplinks (`sparc bench link`)" in text
    assert "| jpeg:quality=1 | 100 | 0 | 100 | 0.2 | 0.1 | 5.00× |" in text
    assert "| sparc | 100 | 0 | 100 | 0.04 | 0.02 | 1.00× |" in text
    assert "| none | 100 | 0 | 100 | none of the rates measured | 5 | – |" in text
    assert "| none | lockstep | unlimited | 0 | 0 | 10/10 |" in text


def test_sweep_speed_gives_the_speed_up_over_one_worker(tmp_path):
    root = tmp_path / "results"
    for workers, wall, rate in ((1, 40.0, 45.0), (2, 22.0, 81.0)):
        _write(root / "sweep_speed" / f"workers{workers}.json", {
            "argv": ["sparc", "bench", "sweep"], "workers": workers, "episodes_this_run": 30,
            "wall_s_this_run": wall, "episodes_per_minute": rate})
    report = Report(root, "results").build()
    text = report.write(tmp_path / "docs" / "RESULTS.md", tmp_path / "docs" / "results")
    assert report.problems == []
    assert assert_traced(report, text, root) >= 10
    assert "| workers1.json | 1 | 30 | 40.0 | 45.0 | 1.00× |" in text
    assert "| workers2.json | 2 | 30 | 22.0 | 81.0 | 1.80× |" in text


def test_missing_and_malformed_files_are_error_lines_not_tracebacks(tmp_path, capsys):
    root = tmp_path / "results"
    _write(root / "bench_codec.json", "{not json")
    _write(root / "experts.json", {"results": [{"task": "lift"}]})
    _write(root / "demo_lockstep.json", {"summary": {}, "sim": {"task": "lift"}})
    _write(root / "sweep" / "sweep.json", {"policy_weights_hash": "abc", "rows": []})
    out = tmp_path / "docs" / "RESULTS.md"
    assert main(["report", "--results", str(root), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"sparc report: {root}/bench_codec.json: not readable as JSON" in err
    assert f"sparc report: {root}/experts.json: no results[0].successes" in err
    assert "demo_lockstep.json: no summary.successes" in err
    text = out.read_text()
    assert f"> **not measured**: {root}/bench_codec.json: not readable as JSON" in text
    assert f"> **not measured**: {root}/sweep/sweep.json: rows is empty" in text
    assert f"> **not measured**: {root}/demo_lockstep.json: no summary.successes" in text
    assert f"> **not measured**: {root}/rtc/*.json: none" in text

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", "--results", str(empty), "--out", str(out)]) == 0
    assert "bench_codec.json: not there" in out.read_text()
    assert main(["report", "--results", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "sparc report: error: --results" in capsys.readouterr().err
