"""`sparc eval-table`: one markdown table from `sparc eval --json` reports.

    sparc eval-table results/rtc/*.json --out results/rtc/TABLE.md

Rows are tasks, columns (delay, method, policy, actions executed per chunk when not
the default 8): success k/n with its Wilson 95 %
interval. The method says how the delay was handled: ``lockstep`` (no delay),
``naive`` (the chunk used as it comes), ``trained`` (training-time real-time
chunking: the committed actions conditioned on) or ``rtc`` (inference-time
guidance), each ``re-anchored`` when the robot shifted the chunks for its committed
actions (`sparc eval --reanchor`; reports without the key predate it), and
``slowed xS`` when each chunk ran S times slower (`sparc eval --slowdown`), ``queued, N
in flight`` for the real-time robot's queue on a step clock (`sparc eval --queue`; ``looks
before gripping`` with `--look-before-grip`), ``on C
frames`` when every frame went through codec C (`sparc eval --codec`; its options and
weights hash where the report has them), ``N flow steps``
where the report records the policy's Euler steps (`sparc eval --flow-steps`). Every
figure comes from the reports; the table says which file.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any


def method(report: dict) -> str:
    suffix = f" slowed x{report['slowdown']:g}" if report.get("slowdown", 1.0) != 1.0 else ""
    if report.get("queue"):  # the real-time robot's queue on a step clock
        suffix += f" queued, {report['max_in_flight'] or 'auto'} in flight"
        if report.get("look_before_grip"):
            suffix += ", looks before gripping"
    if report.get("codec"):  # frames through a codec, not raw
        suffix += f" on {codec_label(report['codec'])} frames"
    if report.get("flow_steps"):  # reports from before `--flow-steps` do not say
        suffix += f", {report['flow_steps']} flow steps"
    if not report.get("delay"):
        return "lockstep" + suffix
    if report.get("guidance") == "rtc":
        base = "rtc"
    else:
        base = "trained" if report.get("committed_passed") else "naive"
    return (f"{base} re-anchored" if report.get("reanchor") else base) + suffix


def codec_label(codec: dict) -> str:
    """``sparc (d4cba038)``, ``h264 crf=46``: the codec, its options but a zoo name, and the
    weights its streams loaded where the report records them (a zoo name can move)."""
    options = " ".join(f"{k}={v}" for k, v in (codec.get("options") or {}).items()
                       if k != "weights")
    weights = codec.get("weights_hash", "")
    return " ".join(p for p in (codec["name"], options, f"({weights[:8]})" if weights else "")
                    if p)


def column(report: dict) -> tuple[int, str, str, int]:
    """A report's column: (delay, method, policy weights hash, actions executed per chunk)."""
    return (int(report.get("delay", 0)), method(report), report["weights_hash"][:8],
            int(report.get("execute", 8)))


def heading(col: tuple[int, str, str, int]) -> str:
    d, m, h, e = col
    return f"d={d} {m} ({h})" + (f" execute {e}" if e != 8 else "")


def grid(reports: list[tuple[Any, dict]]) -> tuple[list[tuple[int, str, str, int]], list[str],
                                                   dict[tuple[str, Any], Any]]:
    """The table's shape from ``(key, report)`` pairs: the columns (sorted), the tasks (in
    order of first appearance), and which key fills each ``(task, column)`` cell and each
    ``("file", column)`` cell (the last report of that column)."""
    columns, where, tasks = [], {}, []
    for key, report in reports:
        col = column(report)
        if col not in columns:
            columns.append(col)
        for task in report["tasks"]:
            if task not in tasks:
                tasks.append(task)
            where[(task, col)] = key
            where[("file", col)] = key
    return sorted(columns), tasks, where


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("reports", nargs="+", type=pathlib.Path, help="`sparc eval --json` files")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="also write it here")


def table(paths: list[pathlib.Path]) -> str:
    reports = {path: json.loads(path.read_text()) for path in paths}
    columns, tasks, where = grid(list(reports.items()))
    cells = {}
    for (task, col), path in where.items():
        if task == "file":
            cells[(task, col)] = path.name
            continue
        r = reports[path]["tasks"][task]
        lo, hi = r["wilson95"]
        cells[(task, col)] = f"{r['successes']}/{r['episodes']} [{100 * lo:.0f}–{100 * hi:.0f}]"
    head = ["task", *(heading(c) for c in columns)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task in [*tasks, "file"]:
        lines.append("| " + " | ".join([task, *(cells.get((task, c), "–") for c in columns)])
                     + " |")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    text = table(args.reports)
    print(text, end="")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0
