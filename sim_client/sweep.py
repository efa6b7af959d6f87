"""`sparc bench sweep`: closed-loop success against bits, for many codec settings.

    sparc bench sweep --codec raw --codec h264:crf=46 \\
        --codec sparc:weights=codec/zoo/sparc-pq1-q1.safetensors \\
        --task all --episodes 30 --workers 2 --out results/sweep

A cell is one (codec setting, task): ``--episodes`` held-out seeds from ``--seed``,
lockstep (or ``--delay``), every transmitted frame of every episode coded as
the stream sends it (one observation per executed chunk), with the policy's
``sparc eval`` protocol. Each finished cell is written to its own JSON file at
once, so an interrupted sweep resumes where it stopped (a cell measured with
another policy, seed range or protocol is measured again). At the end the
cells are gathered into ``sweep.json``, ``sweep.csv`` and a success-vs-bpp plot
per task (log x), one line per codec family.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import pathlib
import re
import sys
import time
from typing import Any

from codec.streams import CodecOptionError, parse_spec
from codec.streams import family as codec_family
from server import flow_steps_key
from sim_client.evaluate import (
    EvalError,
    _tasks,
    add_protocol_arguments,
    check_protocol,
    evaluate_task,
    load_eval_policy,
    policy_flow_steps,
)

log = logging.getLogger(__name__)


def parse_codec(spec: str) -> tuple[str | None, dict[str, Any]]:
    """``"h264:crf=46,gop=8"`` -> ("h264", {"crf": 46, "gop": 8}); ``"none"``: no codec."""
    try:
        return parse_spec(spec)
    except CodecOptionError as e:
        raise EvalError(f"--codec {spec!r}: {e}") from e


def family(spec: str) -> str:
    """The line a setting belongs to in the plot: the codec, or the zoo model's ladder."""
    return codec_family(*parse_codec(spec))


def slug(spec: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", spec).strip("_") or "none"


def _cell_key(args: argparse.Namespace, policy_hash: str, spec: str,
              codec_hash: str, flow_steps: int | None = None) -> dict[str, Any]:
    """What a cell was measured with: a cell whose key differs is measured again (the
    codec's weights hash too: ``sparc`` is an alias that can move along its ladder, and
    the policy's Euler steps, ``flow_steps``, whether asked for or its manifest's)."""
    return {"codec": spec, "codec_weights_hash": codec_hash,
            "policy_weights_hash": policy_hash, "seed": args.seed,
            "episodes": args.episodes, "execute": args.execute, "delay": args.delay,
            "committed": args.committed, "guidance": args.guidance,
            "max_steps": args.max_steps,
            **({"reanchor": args.reanchor} if args.delay else {}),
            **({"slowdown": args.slowdown} if args.slowdown != 1.0 else {}),
            **flow_steps_key(flow_steps),
            **({"queue": True, "max_in_flight": args.max_in_flight,
                "look_before_grip": args.look_before_grip} if args.queue else {})}


QUICK_CODECS = ("none", "jpeg:quality=20", "h264:crf=46", "sparc:weights=perceptual-temporal-q1")
QUICK_EPISODES = 3
DEFAULT_OUT = pathlib.Path("results/sweep")


def apply_quick(args: argparse.Namespace) -> None:
    """``--quick``: one task, a few episodes, a default codec list and a scratch out."""
    if not args.quick:
        return
    args.task, args.episodes = "lift", QUICK_EPISODES
    args.codec = args.codec or list(QUICK_CODECS)
    if args.out == DEFAULT_OUT:
        args.out = pathlib.Path("runs/sweep_quick")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_protocol_arguments(parser, episodes=30, workers=2)
    parser.add_argument("--codec", action="append", default=[], metavar="NAME[:K=V,...]",
                        help="a codec setting, repeatable (none = frames untouched; "
                             "learned models by weights=PATH)")
    parser.add_argument("--out", type=pathlib.Path, default=DEFAULT_OUT,
                        help="one JSON per cell here, plus sweep.json/.csv/.png")
    parser.add_argument("--quick", action="store_true",
                        help=f"a few minutes' check of the whole path: Lift, {QUICK_EPISODES} "
                             "episodes per codec, codecs " + " ".join(QUICK_CODECS)
                             + " unless --codec is given, out runs/sweep_quick unless --out is")
    parser.add_argument("--gather-only", action="store_true",
                        help="measure nothing: gather the cells already in --out into "
                             "sweep.json/.csv/.png, whatever they were measured with (cells "
                             "not measured yet are left out)")


def open_streams(spec: str, cameras: tuple[str, ...]):
    """The setting's codec streams (None for ``none``) and its weights hash ("" if none)."""
    from sim_client.evaluate import CodecStreams

    name, options = parse_codec(spec)
    if not name:
        return None, ""
    streams = CodecStreams(name, options, cameras)
    return streams, next(iter(streams.encoders.values())).weights_hash or ""


def gather(out: pathlib.Path, specs: list[str], tasks: list[str]) -> list[dict[str, Any]]:
    rows = []
    for spec in specs:
        for task in tasks:
            path = out / slug(spec) / f"{task}.json"
            if not path.exists():
                continue
            cell = json.loads(path.read_text())
            r = cell["result"]
            rows.append({"codec": spec, "family": family(spec), "task": task,
                         "successes": r["successes"], "episodes": r["episodes"],
                         "success_rate": r["success_rate"], "wilson_lo": r["wilson95"][0],
                         "wilson_hi": r["wilson95"][1], "mean_bpp": r.get("mean_bpp"),
                         "mean_payload_bytes": r.get("mean_payload_bytes"),
                         "wall_s": r["wall_s"]})
    return rows


def plot(rows: list[dict[str, Any]], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        by_family: dict[str, list] = {}
        for r in rows:
            if r["task"] == task and r["mean_bpp"]:
                by_family.setdefault(r["family"], []).append(r)
        for fam, pts in sorted(by_family.items()):
            pts.sort(key=lambda r: r["mean_bpp"])
            x = [p["mean_bpp"] for p in pts]
            y = [100 * p["success_rate"] for p in pts]
            err = [[100 * (p["success_rate"] - p["wilson_lo"]) for p in pts],
                   [100 * (p["wilson_hi"] - p["success_rate"]) for p in pts]]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=fam)
        ax.set_xscale("log")
        ax.set_xlabel("bits per pixel (y + z, all transmitted frames)")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-5, 105)
        ax.set_title(task)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import torch

    apply_quick(args)
    if not args.codec:
        raise EvalError("give at least one --codec (e.g. --codec none --codec h264:crf=46)")
    tasks = _tasks(args.task)
    specs = list(dict.fromkeys(args.codec))
    for spec in specs:
        parse_codec(spec)
    torch.set_num_threads(max(1, args.threads))
    policy = load_eval_policy(args.policy, args.guidance, args.flow_steps)
    check_protocol(args, policy)
    args.out.mkdir(parents=True, exist_ok=True)
    t0, measured = time.perf_counter(), 0
    for spec in specs:
        for task in tasks:
            path = args.out / slug(spec) / f"{task}.json"
            if args.gather_only:
                continue
            streams, codec_hash = open_streams(spec, tuple(policy.cameras))
            key = _cell_key(args, policy.weights_hash, spec, codec_hash,
                            policy_flow_steps(policy))
            if path.exists() and json.loads(path.read_text()).get("key") == key:
                log.info("cell %s / %s: done before, kept", spec, task)
                continue
            result = evaluate_task(task, policy, args, streams)
            measured += result["episodes"]
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps({"key": key, "task": task, "result": result}, indent=1))
            tmp.replace(path)
            print(f"{spec:<48} {task:<13} {result['successes']:>3}/{result['episodes']:<3} "
                  f"bpp {result.get('mean_bpp') or 0:.4f}", flush=True)
    wall = time.perf_counter() - t0
    rows = gather(args.out, specs, tasks)
    summary = {"policy": str(args.policy), "policy_weights_hash": policy.weights_hash,
               "argv": [pathlib.Path(sys.argv[0]).name, *sys.argv[1:]],
               "wall_s_this_run": round(wall, 1), "episodes_this_run": measured,
               "episodes_per_minute": round(60 * measured / wall, 2) if measured else None,
               "workers": args.workers, "rows": rows}
    (args.out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n")
    with (args.out / "sweep.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["codec"])
        w.writeheader()
        w.writerows(rows)
    if rows:
        plot(rows, args.out / "sweep.png")
    print(f"{measured} episodes in {wall:.0f} s"
          + (f" ({60 * measured / wall:.1f}/min)" if measured else "")
          + f"; {args.out}/sweep.json, .csv, .png")
    return 0
