"""The figures of `sparc demo`, from the sim's results (one record per answered observation).

Every record holds the sim's own timings (``capture_ms``: rendering every camera;
``e2e_ms``: capture start -> actions received) and the server's ``timings`` of
the chunk, which carry the edge's per-camera figures (see ``server/daemon.py``).
Per observation:

    capture     the sim renders every camera
    encode      sum over cameras of the edge's encode_ms (one encoder thread)
    network     mean over cameras of edge publish -> server receive
    decode      sum over cameras of the server's decode_ms (one decoder thread)
    policy      the server's policy_ms
    end-to-end  the sim's capture start -> actions received

bpp is the paper's figure, ``latent_bytes * 8 / (H * W)`` per frame (y and z
alone); bytes on the wire per observation are every frame message as packed
plus the obs message.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

STAGES = ("capture", "encode", "network", "decode", "policy", "end-to-end")


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _per_camera(server: dict[str, float], name: str, cameras: tuple[str, ...]) -> list[float]:
    return [server[f"{name}.{c}"] for c in cameras if f"{name}.{c}" in server]


def stage_samples(records: list[dict], cameras: tuple[str, ...]) -> dict[str, list[float]]:
    """Per-observation samples of each stage (an observation lacking a figure is skipped)."""
    out: dict[str, list[float]] = {s: [] for s in STAGES}
    for r in records:
        server = r.get("server", {})
        out["capture"].append(r["capture_ms"])
        out["end-to-end"].append(r["e2e_ms"])
        for stage, name, reduce in (("encode", "encode_ms", sum), ("decode", "decode_ms", sum),
                                    ("network", "network_ms", np.mean)):
            values = _per_camera(server, name, cameras)
            if len(values) == len(cameras):
                out[stage].append(float(reduce(values)))
        if "policy_ms" in server:
            out["policy"].append(server["policy_ms"])
    return out


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "p50": None, "p95": None, "mean": None}
    a = np.asarray(values, dtype=np.float64)
    p50, p95 = np.percentile(a, [50, 95])
    return {"n": int(a.size), "p50": float(p50), "p95": float(p95), "mean": float(a.mean())}


def sim_speed(episodes: list[dict[str, Any]], control_freq: float) -> float | None:
    """Control steps run per wall-clock second, as a fraction of ``control_freq`` (None
    without wall time): under 1 the real-time loop fell behind and dropped ticks (overruns
    of more than one period), so the robot's world ran in partial slow motion and its
    answers came fewer steps late than the wall clock says."""
    wall = sum(e.get("wall_s", 0.0) for e in episodes)
    return sum(e["steps"] for e in episodes) / wall / control_freq if wall > 0 else None


def summarize(sim: dict[str, Any], cameras: tuple[str, ...], height: int,
              width: int) -> dict[str, Any]:
    """The demo's figures from the sim's results JSON."""
    records = sim.get("observations", [])
    episodes = sim.get("episodes", [])
    k, n = sum(bool(e["success"]) for e in episodes), len(episodes)
    bpp, wire_bytes, payload = [], [], []
    for r in records:
        server = r.get("server", {})
        latent = _per_camera(server, "latent_bytes", cameras)
        bpp += [8.0 * b / (height * width) for b in latent]
        frames = _per_camera(server, "wire_bytes", cameras)
        if len(frames) == len(cameras):
            wire_bytes.append(sum(frames) + r["obs_bytes"])
            payload.append(sum(_per_camera(server, "payload_bytes", cameras)))
    lo, hi = wilson_interval(k, n)
    speed = sim_speed(episodes, sim["control_freq"]) if sim.get("run_mode") == "realtime" else None
    return {
        "episodes": n, "successes": k, "success_rate": k / n if n else None,
        "wilson95": [lo, hi], "seeds": [e["seed"] for e in episodes],
        "steps": sum(e["steps"] for e in episodes),
        "stalls": sum(e["stalls"] for e in episodes),
        "timeouts": sum(e["timeouts"] for e in episodes),
        "observations": sum(e["observations"] for e in episodes),
        "chunks": len(records),
        "bpp": percentiles(bpp),
        "wire_bytes_per_obs": percentiles(wire_bytes),
        "payload_bytes_per_obs": percentiles(payload),
        "raw_bytes_per_obs": percentiles([r["raw_bytes"] for r in records]),
        # control steps from an observation to its answer: the delay `sparc eval --queue
        # --delay D` replays (records from before the sim wrote late_steps have none)
        "answer_delay_steps": percentiles([r["late_steps"] for r in records
                                           if "late_steps" in r]),
        **({"sim_speed": speed} if speed is not None else {}),
        "latency_ms": {s: percentiles(v) for s, v in stage_samples(records, cameras).items()},
    }


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_table(summary: dict[str, Any], title: str) -> str:
    s = summary
    rate = s["success_rate"]
    lo, hi = s["wilson95"]
    bpp, wire_b, raw = s["bpp"], s["wire_bytes_per_obs"], s["raw_bytes_per_obs"]
    late = s["answer_delay_steps"]
    lines = [
        title,
        "",
        f"  success             {s['successes']}/{s['episodes']}  "
        f"{_f(None if rate is None else 100 * rate, '.1f')} %   "
        f"(Wilson 95 % [{100 * lo:.1f}, {100 * hi:.1f}])",
        f"  bpp (y + z)         {_f(bpp['mean'], '.4f')} mean, {_f(bpp['p50'], '.4f')} p50 "
        f"over {bpp['n']} frames",
        f"  bytes on the wire   {_f(wire_b['mean'], '.0f')} per observation "
        f"(frames + obs; raw frames to the edge: {_f(raw['mean'], '.0f')})",
        f"  steps / stalls      {s['steps']} / {s['stalls']}   observations {s['observations']}, "
        f"chunks {s['chunks']}, timeouts {s['timeouts']}",
        f"  answer delay        {_f(late['p50'], '.0f')} control steps p50, "
        f"{_f(late['p95'], '.0f')} p95 (observation to its answer)"
        + (f"; the sim ran at {s['sim_speed']:.2f} x real time" if "sim_speed" in s else ""),
        "",
        f"  {'stage':<12}{'p50 ms':>10}{'p95 ms':>10}{'n':>7}",
        f"  {'-' * 39}",
    ]
    for stage in STAGES:
        t = s["latency_ms"][stage]
        lines.append(f"  {stage:<12}{_f(t['p50'], '.1f'):>10}{_f(t['p95'], '.1f'):>10}"
                     f"{t['n']:>7}")
    return "\n".join(lines)
