"""`sparc bench soak` without daemons: the fault spec, the RSS slopes, throughput, latency and
stall figures of a run's samples, the counts and the printed summary (the soak itself: the
slow test in tests/integration/test_soak_e2e.py)."""

from __future__ import annotations

import argparse

import pytest

from sparc_stream import relay, soak
from sparc_stream.config import ConfigError, dataclass_from_args
from sparc_stream.faults import FaultConfig

START, END, PERIOD = 10.0, 130.0, 5.0  # streaming from START to END, a sample every PERIOD


def sample(t: float, **over) -> dict:
    """A sample as Soak.sample takes it, counters growing at fixed rates while streaming."""
    on = max(0.0, min(t, END) - START)
    s = {"t_s": t, "streaming": START <= t <= END,
         "rss_mib_sim": 300.0 + on / 60.0,  # 1 MiB a minute (its records)
         "rss_mib_edge": 150.0 + min(on, 30.0),  # warms up for 30 s, then flat
         "rss_mib_server": 400.0 + 0.5 * on / 60.0,
         "rss_mib_relay": 80.0 if t < 60 else None,  # gone: left out of the fit
         "observations": int(5 * on), "chunks": int(5 * on), "stalls": 0,
         "episodes": int(on // 20), "frames_sent": int(15 * on),
         "frames_decoded": int(14 * on), "frame_bytes_sent": int(15_000 * on),
         "relay_up_bytes": int(16_000 * on), "relay_injected": int(on // 10)}
    for p in soak.PROCESSES:
        s[f"alive_{p}"] = True
    s.update(over)
    return s


def samples(stalls_at: dict[float, int] | None = None) -> list[dict]:
    out, total = [], 0
    for i in range(int(END // PERIOD) + 2):
        t = i * PERIOD
        total += (stalls_at or {}).get(t, 0)
        out.append(sample(t, stalls=total))
    return out


def test_slope_is_a_least_squares_fit_per_minute():
    t = [0.0, 30.0, 60.0, 90.0]
    assert soak.slope_per_minute(t, [10.0, 11.0, 12.0, 13.0]) == pytest.approx(2.0)
    assert soak.slope_per_minute(t, [10.0, None, 12.0, None]) == pytest.approx(2.0)
    assert soak.slope_per_minute(t, [5.0, 5.0, 5.0, 5.0]) == pytest.approx(0.0, abs=1e-12)
    assert soak.slope_per_minute([0.0], [1.0]) is None
    assert soak.slope_per_minute([1.0, 1.0], [1.0, 2.0]) is None


def test_summary_fits_rss_over_the_second_half_and_the_whole_stream():
    ss = samples()
    records = [{"e2e_ms": 100.0 + i % 50, "roundtrip_ms": 80.0} for i in range(5 * 120)]
    episodes = [{"stalls": 6, "stalls_before_first_chunk": 6, "steps": 400, "success": True,
                 "interrupted": False} for _ in range(6)]
    soak.fill_intervals(ss, records, episodes)
    s = soak.summarize(ss, records, episodes)
    assert s["streamed_s"] == pytest.approx(END - START)
    rss = s["rss"]
    assert rss["edge"]["slope_mib_per_min_second_half"] == pytest.approx(0.0, abs=1e-9)
    assert rss["edge"]["slope_mib_per_min_whole"] > 5  # the warm-up is in the whole fit
    assert rss["edge"]["first_mib"] == 150.0 and rss["edge"]["max_mib"] == 180.0
    assert rss["server"]["slope_mib_per_min_second_half"] == pytest.approx(0.5, abs=1e-3)
    assert rss["sim"]["slope_mib_per_min_whole"] == pytest.approx(1.0, abs=1e-3)
    assert rss["relay"]["last_mib"] == 80.0  # the samples after it went are left out
    tp = s["throughput"]
    assert tp["observations_per_s"] == pytest.approx(5.0)
    assert tp["frames_decoded_per_s"] == pytest.approx(14.0)
    assert tp["link_up_bytes_per_s"] == pytest.approx(16_000.0)
    lat = s["obs_to_action_ms"]
    assert lat["n"] == 600 and lat["p50"] == pytest.approx(124.5) and lat["max"] == 149.0
    assert lat["p95"] <= lat["p99"] <= lat["max"]
    assert s["episodes"] == {"finished": 6, "successes": 6, "interrupted": 0}
    # Every interval's chunks have their latency; those before streaming none.
    assert ss[0]["interval_latency_n"] == 0 and ss[5]["interval_latency_n"] == 25
    assert sum(x["interval_latency_n"] for x in ss) == len(records)


def test_stalls_at_episode_starts_and_near_faults_are_explained():
    # 3 stalls at t=20 (episode 0 began then: its start-up), 4 at t=60 (faults injected
    # around it), 2 at t=100 with no fault anywhere near.
    ss = samples({20.0: 3, 60.0: 4, 100.0: 2})
    for s in ss:
        s["relay_injected"] = 0 if s["t_s"] < 55 else (1 if s["t_s"] < 65 else 2)
    episodes = [{"stalls": 3, "stalls_before_first_chunk": 3, "steps": 100, "success": False,
                 "interrupted": False}, {"stalls": 6, "stalls_before_first_chunk": 0,
                                         "steps": 100, "success": True, "interrupted": True}]
    for s in ss:  # episode 0 starts with the stream (t=10), episode 1 at t=95
        s["episodes"] = 0 if s["t_s"] < 95 else 1
        s["observations"] = 0 if s["t_s"] < 20 else s["observations"]
    soak.fill_intervals(ss, [], episodes)
    s = soak.summarize(ss, [], episodes)
    st = s["stalls"]
    assert (st["total"], st["at_episode_start"], st["elsewhere"]) == (9, 3, 6)
    assert st["with_stalls"] == 2 and st["unexplained"] == 1 and st["unexplained_stalls"] == 2
    assert s["episodes"] == {"finished": 1, "successes": 0, "interrupted": 1}
    assert s["obs_to_action_ms"]["n"] == 0 and s["obs_to_action_ms"]["p50"] is None


def test_no_streaming_samples_summarize_to_nothing():
    s = soak.summarize([sample(0.0, streaming=False)], [], [])
    assert s["streamed_s"] == 0.0 and s["rss"] == {} and s["throughput"] == {}


def test_faults_spec_parses_to_what_the_relay_takes():
    f = soak.parse_faults("drop=0.02, reorder=0.05,delay-ms=20,kinds=obs+frame", seed=7)
    assert (f.drop, f.reorder, f.delay_ms, f.kinds, f.seed) == (0.02, 0.05, 20.0,
                                                                ("obs", "frame"), 7)
    assert not soak.parse_faults("none", 1).active()
    p = argparse.ArgumentParser()
    relay.add_arguments(p)
    argv = ["--edge-listen", "tcp/127.0.0.1:7000", "--server-listen", "tcp/127.0.0.1:7001",
            "--seed", "7", *soak.relay_fault_argv(f, ["up"])]
    cfg = dataclass_from_args(relay.RelayConfig, p.parse_args(argv))
    assert cfg.faults == f and cfg.fault_directions == ("up",)
    assert soak.fault_summary(f) == "drop=0.02,reorder=0.05,delay_ms=20 on obs+frame"


@pytest.mark.parametrize("spec", ["drop", "loss=0.1", "drop=lots", "drop=1.5", "kinds=video",
                                  "seed=3"])
def test_bad_faults_are_refused(spec):
    with pytest.raises(ConfigError):
        soak.parse_faults(spec, 0)


def test_counts_split_what_the_relay_injected_from_what_the_daemons_counted():
    relay_counters = {"up.dropped.frame": 5, "up.dropped.obs": 1, "down.corrupted.actions": 2,
                      "up.held.frame": 3, "up.reordered.frame": 2, "up.forwarded.frame": 900,
                      "up.bytes.frame": 10**6, "up.delayed.frame": 900, "tokens_mirrored.edge": 2}
    telemetry = {
        "sim:robot0": {"counters": {"stalls": 4, "rejected": 2, "rejected.actions.crc": 2,
                                    "obs_timeouts": 1}},
        "edge:robot0": {"counters": {"refresh_requested.front": 3, "refresh_served.front": 3,
                                     "refresh_frames.front": 4, "sent.frame": 900}},
        "server:robot0:host": {"counters": {"refresh_requested.front": 3, "resumed.front": 3,
                                            "dropped.awaiting_refresh.front": 2,
                                            "decode_errors.front.stream_gap": 3,
                                            "decoded.front": 880}}}
    c = soak.counts(telemetry, relay_counters)
    inj = c["injected_by_relay"]
    assert (inj["total"], inj["dropped"], inj["corrupted"], inj["held"], inj["reordered"]) == (
        11, 6, 2, 3, 2)
    assert "up.forwarded.frame" not in inj["by_kind"] and "up.delayed.frame" not in inj["by_kind"]
    assert c["refreshes"] == {"requested_by_server": 3, "requests_seen_by_edge": 3,
                              "served_by_edge": 3, "refresh_frames_sent": 4,
                              "streams_resumed": 3}
    assert c["counted_by_daemons"]["server"] == {"decode_errors.front.stream_gap": 3,
                                                 "dropped.awaiting_refresh.front": 2}
    assert c["counted_by_daemons"]["sim"] == {"obs_timeouts": 1, "rejected.actions.crc": 2}
    assert c["frames"]["decoded_by_server"] == 880


def test_summary_prints_slopes_exits_and_counts():
    ss = samples({60.0: 2})
    soak.fill_intervals(ss, [], [])
    telemetry = {"server:robot0:h": {"counters": {"dropped.stale.agentview": 2,
                                                  "dropped.stale.sideview": 1}}}
    report = {"summary": soak.summarize(ss, [], []), "counts": soak.counts(telemetry, {}),
              "cameras": ["agentview", "sideview"],
              "sample_s": PERIOD, "task": "lift", "codec": "h264",
              "faults": {"summary": soak.fault_summary(FaultConfig(drop=0.1))},
              "exits": [{"process": "server", "code": -11, "t_s": 70.0}],
              "exit_codes": {"sim": 130, "edge": 0, "server": -11, "relay": 0}}
    text = soak.format_summary(report)
    assert "server exited with code -11 at 70 s" in text and "EXITED -11" in text
    assert "+0.500" in text  # the server's slope, MiB/min
    assert "faults drop=0.1 on obs+frame+actions+control" in text
    assert "server     dropped.stale 3" in text
