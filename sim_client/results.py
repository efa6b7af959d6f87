"""What `sparc sim` reports: per-episode results, the JSON file, the table it prints."""

from __future__ import annotations

import json
import logging
import pathlib
from dataclasses import asdict, dataclass, field

import numpy as np

from sparc_stream.daemon_config import SimConfig
from sparc_stream.telemetry import Metrics

log = logging.getLogger(__name__)


@dataclass
class EpisodeResult:
    index: int
    seed: int
    success: bool = False
    steps: int = 0
    stalls: int = 0
    stalls_before_first_chunk: int = 0
    observations: int = 0
    chunks: int = 0
    timeouts: int = 0  # lockstep: re-published; realtime: gave up waiting for an answer
    dropped_actions: int = 0  # actions of a chunk for steps already executed
    stale_answers: int = 0  # chunks answering no observation of this episode
    server_drops: int = 0  # observations in flight the server said it gave up on (re-observed)
    overruns: int = 0  # realtime ticks that ran longer than the control period
    looks: int = 0  # stops to observe before a gripper change (look_before_grip)
    unlooked: int = 0  # answers dropped while looking: planned from an older pose
    interrupted: bool = False  # stopped (SIGINT/SIGTERM) before success or the horizon
    roundtrip_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0

    def summary(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k != "roundtrip_ms"}
        rt = np.asarray(self.roundtrip_ms)
        out["roundtrip_ms_p50"] = float(np.percentile(rt, 50)) if rt.size else None
        out["roundtrip_ms_p95"] = float(np.percentile(rt, 95)) if rt.size else None
        return out


def report(cfg: SimConfig, client, metrics: Metrics, complete: bool, wall_s: float) -> dict:
    """Everything `--results-json` holds; ``client`` is the SimClient that ran."""
    episodes = [e.summary() for e in client.results]
    n = len(episodes)
    return {
        "robot": cfg.robot, "task": cfg.task, "run_mode": cfg.run_mode,
        "cameras": list(cfg.cameras), "image_size": [cfg.image_height, cfg.image_width],
        "chunk_size": client.chunk_size, "chunk_size_threshold": cfg.chunk_size_threshold,
        "aggregation": cfg.aggregation, "control_freq": cfg.control_freq,
        "extra_latency_ms": cfg.extra_latency_ms, "extra_jitter_ms": cfg.extra_jitter_ms,
        "committed": cfg.committed, "max_in_flight": cfg.max_in_flight,
        "hold_for_answer": cfg.hold_for_answer, "reanchor": cfg.reanchor,
        "look_before_grip": cfg.look_before_grip,
        "delay_margin_steps": cfg.delay_margin_steps,
        "horizon": client.horizon, "complete": complete, "wall_s": round(wall_s, 2),
        "success_rate": sum(e["success"] for e in episodes) / n if n else None,
        "episodes": episodes, "observations": client.records,
        "telemetry": {"counters": metrics.counters(), "timings": metrics.summary()},
    }


def format_table(report: dict) -> str:
    head = (f"{'episode':>7} {'seed':>6} {'success':>7} {'steps':>6} {'stalls':>6} "
            f"{'obs':>5} {'timeouts':>8} {'rtt p50 ms':>10} {'rtt p95 ms':>10}")
    lines = [head, "-" * len(head)]
    for e in report["episodes"]:
        p50, p95 = e["roundtrip_ms_p50"], e["roundtrip_ms_p95"]
        lines.append(f"{e['index']:>7} {e['seed']:>6} {'yes' if e['success'] else 'no':>7} "
                     f"{e['steps']:>6} {e['stalls']:>6} {e['observations']:>5} "
                     f"{e['timeouts']:>8} {_ms(p50):>10} {_ms(p95):>10}")
    rate = report["success_rate"]
    lines.append(f"{report['run_mode']} {report['task']}: success "
                 f"{'-' if rate is None else f'{100 * rate:.0f} %'} over "
                 f"{len(report['episodes'])} episodes, {report['wall_s']:.0f} s")
    return "\n".join(lines)


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def write_json(path: pathlib.Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(report, indent=1) + "\n")
    tmp.replace(path)  # a reader (the demo) never sees half a file
    log.info("wrote %s", path)
