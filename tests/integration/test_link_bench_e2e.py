"""`sparc bench link` end to end: the real sim, edge, relay and server on an emulated uplink.

Slow: ``--quick`` (4 codecs in real time at 1 Mbit/s and 100 ms one way, each with its
lockstep reference, 3 Lift episodes a cell) must finish within 10 minutes on 2 cores,
respect the link's rate, show raw frames queueing, and keep its cells when run again.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from sparc_stream import netns

SPARC = [sys.executable, "-m", "sparc_stream.cli"]
RAW_OBS_BITS = 3 * 128 * 128 * 3 * 8  # three 128x128 RGB frames


def bench(*argv: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([*SPARC, "bench", "link", *argv], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_quick_runs_every_codec_on_the_link_within_ten_minutes_and_resumes(tmp_path):
    t0 = time.monotonic()
    out = bench("--quick", "--out", str(tmp_path), timeout=1200)
    wall = time.monotonic() - t0
    assert out.returncode == 0, out.stderr[-3000:]
    assert wall < 600, f"--quick took {wall:.0f} s"
    summary = json.loads((tmp_path / "link.json").read_text())
    rows = {(r["codec"], r["run_mode"]): r for r in summary["rows"]}
    assert set(rows) == {(c, m) for c in ("none", "jpeg", "h264", "sparc")
                         for m in ("lockstep", "realtime")}
    for (_, mode), r in rows.items():
        assert r["episodes"] == 3 and r["seeds"] == "42 43 44", r
        assert r["frames_sent"] > 0 and r["answered"] > 0, r
        if mode == "realtime":
            assert r["shaper"] == "relay" and r["bandwidth_mbit"] == 1.0
            assert r["up_kbit_s"] <= 1000 * 1.02, r  # the link's rate holds
            assert r["obs_to_action_p50_ms"] >= 200, r  # two 100 ms one-way trips at least
    raw = rows[("none", "realtime")]
    # A raw observation takes 1.18 s to cross 1 Mbit/s: it queues, answers come late,
    # the robot stalls; nothing crashes.
    assert raw["obs_to_action_p50_ms"] >= 1000 * RAW_OBS_BITS / 1e6 + 200, raw
    assert raw["stalls"] > rows[("h264", "realtime")]["stalls"]
    cell = json.loads(next((tmp_path / "cells" / "none").glob("realtime_*.json")).read_text())
    assert cell["result"]["link"]["up"]["queue_ms"]["p95"] > 500
    assert cell["relay"]["rates"] == {"up": {"kbit": 1000.0, "queue_bytes": 250_000}}
    assert (tmp_path / "link.csv").exists() and (tmp_path / "link.png").exists()
    assert "thinnest uplink within 5 points of lockstep" in out.stdout

    again = bench("--quick", "--out", str(tmp_path), timeout=120)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done before, kept") == 8
    assert "0 cells measured" in again.stdout


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_tbf_shapes_the_uplink_in_the_kernel(tmp_path):
    why = netns.available()
    if why is not None:
        pytest.skip(f"no network namespaces with tc tbf here: {why}")
    out = bench("--shaper", "tbf", "--codec", "none", "--no-reference", "--episodes", "1",
                "--bandwidth-mbit", "1", "--delay-ms", "20", "--loss-pct", "0",
                "--out", str(tmp_path), timeout=500)
    assert out.returncode == 0, out.stderr[-3000:]
    (row,) = json.loads((tmp_path / "link.json").read_text())["rows"]
    assert row["shaper"] == "tbf"
    assert row["obs_to_action_p50_ms"] >= 1000 * RAW_OBS_BITS / 1e6, row
    cell = json.loads(next((tmp_path / "cells" / "none").glob("*.json")).read_text())
    tbf = cell["shaper"]["tbf"]["up"]
    seconds = cell["result"]["episode_seconds"]
    assert tbf["sent_bytes"] > 0.5 * RAW_OBS_BITS / 8  # the frames crossed the veth pair
    assert tbf["sent_bytes"] * 8 / seconds <= 1e6 * 1.1  # at the rate (the start-up too)
    assert subprocess.run(["ip", "netns", "list"], capture_output=True,
                          text=True).stdout.count("sparc-link-") == 0
