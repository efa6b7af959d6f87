"""`sparc report`: docs/RESULTS.md and its plots, from the committed JSON alone.

    sparc report [--results results] [--out docs/RESULTS.md] [--plots docs/results]

Sections: closed-loop success against bpp per task (every ``sweep*/sweep.json``, with
the raw-image row of the lockstep report of the same policy, ``eval_raw.json`` first)
and a plot per task; the bpp each codec family needs to reach 95 % of raw-image
success, against SPARC's; the per-component codec latency (paper Table 2,
``bench_codec.json``); real time against lockstep (``demo_*.json``, and ``rtc/*.json``
and ``queue/*.json`` laid out as `sparc eval-table` lays them out); the offline rate-distortion
(``eval_codec.json``, ``rd/*.json``, per task where a file has ``per_task``); the
scripted experts. Under each table, the command line that made its JSON: the JSON's
own ``argv``, else the command results/README.md gives for that file.

No figure is typed: every number in a table is a :class:`Figure`, a value read at one
path of one JSON file, or computed from such values (a ratio, a mean, a Wilson interval
where a file lacks one), so a test can trace each rendered number back to the files. A
missing file gives a "not measured" line; a file that is not JSON, or lacks what its
table needs, gives that line with the reason, a warning on stderr and exit status 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import json
import logging
import os
import pathlib
import platform
import re
import shlex
import subprocess
import sys
from collections.abc import Callable
from typing import Any

from codec.streams import family
from sim_client.eval_table import grid, heading
from sim_client.evaluate import wilson_interval
from sparc_stream.config import ConfigError

log = logging.getLogger(__name__)

REACH = 0.95  # "bpp to reach": the share of raw-image success a codec point must keep
SPARC_PREFIX = "sparc"  # the others' bpp is divided by the best family named so

# How a computed figure is computed from its inputs' values.
OPS: dict[str, Callable[..., Any]] = {
    "ratio": lambda a, b: a / b,
    "mean": lambda *v: sum(v) / len(v),
    "wilson_lo": lambda k, n: wilson_interval(int(k), int(n))[0],
    "wilson_hi": lambda k, n: wilson_interval(int(k), int(n))[1],
    # a learned codec's ladder from its zoo name, as `sparc eval-codec` names it now
    "family": lambda model: family("sparc", {"weights": model}),
}


class ReportDataError(ValueError):
    """A results file is not JSON, or lacks what its table needs."""


class NotMeasured(ReportDataError):
    """A results file is not there: its table is "not measured", no error."""


@dataclasses.dataclass(frozen=True)
class Figure:
    """One value in a table: read at ``path`` of ``source`` (``path`` empty: the file's own
    name), or computed by ``op`` from ``inputs``. Shown as ``value * scale`` in ``fmt``;
    a string (a codec spec, a model id) as it is, a flag as yes or no."""

    value: Any
    fmt: str = ""
    scale: float = 1
    source: str = ""
    path: tuple = ()
    op: str = ""
    inputs: tuple[Figure, ...] = ()

    @property
    def text(self) -> str:
        if isinstance(self.value, str):
            return self.value
        if isinstance(self.value, bool):
            return "yes" if self.value else "no"
        return format(self.value * self.scale if self.scale != 1 else self.value, self.fmt)


def computed(op: str, *inputs: Figure, fmt: str, scale: float = 1) -> Figure:
    return Figure(OPS[op](*(f.value for f in inputs)), fmt, scale, op=op, inputs=inputs)


# A cell: literal strings (no digits: those must be figures), figures, None ("–").
Cell = tuple
_DIGIT = re.compile(r"\d")


def render_cell(cell: Cell) -> str:
    out = []
    for part in cell:
        if part is None:
            out.append("–")
        elif isinstance(part, Figure):
            out.append(part.text)
        elif _DIGIT.search(part):
            raise ValueError(f"typed figure {part!r} in a table cell: read it from a JSON file")
        else:
            out.append(part)
    return "".join(out)


@dataclasses.dataclass
class Table:
    head: list[str]
    rows: list[list[Cell]]

    def figures(self, row: int) -> list[Figure]:
        return [p for cell in self.rows[row] for p in cell if isinstance(p, Figure)]

    def markdown(self) -> str:
        lines = ["| " + " | ".join(self.head) + " |", "|" + "---|" * len(self.head)]
        lines += ["| " + " | ".join(render_cell(c) for c in row) + " |" for row in self.rows]
        return "\n".join(lines)


def _path_text(path: tuple) -> str:
    return "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path).lstrip(".")


class Source:
    """One JSON file under the results folder, read once; figures from it name it."""

    def __init__(self, root: pathlib.Path, rel: str, shown: str):
        self.rel, self.shown = rel, f"{shown}/{rel}"
        try:
            self.data = json.loads((root / rel).read_text())
        except FileNotFoundError as e:
            raise NotMeasured(f"{self.shown}: not there") from e
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ReportDataError(f"{self.shown}: not readable as JSON ({e})") from e

    def has(self, *path) -> bool:
        try:
            return self.get(*path) is not None
        except ReportDataError:
            return False

    def get(self, *path) -> Any:
        node = self.data
        for i, key in enumerate(path):
            try:
                node = node[key]
            except (KeyError, IndexError, TypeError) as e:
                raise ReportDataError(f"{self.shown}: no {_path_text(path[:i + 1])}") from e
        return node

    def items(self, *path, kind: type = dict) -> Any:
        node = self.get(*path)
        if not isinstance(node, kind):
            raise ReportDataError(f"{self.shown}: {_path_text(path)} is not a {kind.__name__}")
        return node

    def rows(self, *path) -> list:
        """The list at ``path``, one table row an entry: an empty one is not measured."""
        node = self.items(*path, kind=list)
        if not node:
            raise ReportDataError(f"{self.shown}: {_path_text(path)} is empty")
        return node

    def fig(self, *path, fmt: str = "", scale: float = 1) -> Figure:
        value = self.get(*path)
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        if not (numeric or isinstance(value, str | bool)) or (fmt and not numeric):
            raise ReportDataError(f"{self.shown}: {_path_text(path)} = {value!r} is not "
                                  f"{'a number' if fmt else 'a number, a name or a flag'}")
        return Figure(value, fmt, scale, self.rel, tuple(path))

    def opt(self, *path, fmt: str = "", scale: float = 1) -> Figure | None:
        """The figure, or None where the file does not record it."""
        return self.fig(*path, fmt=fmt, scale=scale) if self.has(*path) else None

    def name(self) -> Figure:
        return Figure(pathlib.PurePosixPath(self.rel).name, source=self.rel)

    def interval(self, base: tuple, fmt: str, scale: float = 1) -> tuple[Figure, Figure]:
        """The Wilson 95 % interval recorded at ``base`` (``wilson95`` or ``wilson_lo`` /
        ``wilson_hi``), else computed from its ``successes`` and ``episodes``."""
        if self.has(*base, "wilson95"):
            return (self.fig(*base, "wilson95", 0, fmt=fmt, scale=scale),
                    self.fig(*base, "wilson95", 1, fmt=fmt, scale=scale))
        if self.has(*base, "wilson_lo"):
            return (self.fig(*base, "wilson_lo", fmt=fmt, scale=scale),
                    self.fig(*base, "wilson_hi", fmt=fmt, scale=scale))
        k, n = self.fig(*base, "successes"), self.fig(*base, "episodes")
        return (computed("wilson_lo", k, n, fmt=fmt, scale=scale),
                computed("wilson_hi", k, n, fmt=fmt, scale=scale))


def readme_commands(path: pathlib.Path) -> list[tuple[list[str], str]]:
    """results/README.md's table: (file patterns of a row, its command), rows in order."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.lstrip().startswith("|") or len(cells) < 3 or set(cells[0]) <= set("-: "):
            continue
        patterns = re.findall(r"`([^`]+)`", cells[0])
        commands = re.findall(r"`([^`]+)`", "|".join(cells[2:]))
        if patterns and commands:
            rows.append((patterns, commands[0]))
    return rows


def _matches(rel: str, pattern: str) -> bool:
    return (rel == pattern or fnmatch.fnmatch(rel, pattern)
            or (pattern.endswith("/") and rel.startswith(pattern)))


@dataclasses.dataclass
class Point:
    """A sweep cell as the plots and the reach table use it."""

    sweep: str
    task: str
    family: Figure
    codec: Figure
    bpp: Figure | None
    rate: Figure
    lo: Figure
    hi: Figure


@dataclasses.dataclass
class Raw:
    source: Source
    task: str
    k: Figure
    n: Figure
    rate: Figure
    lo: Figure
    hi: Figure


class Report:
    """The report's blocks (markdown text and tables) from the files under ``root``."""

    def __init__(self, root: pathlib.Path, shown: str | None = None):
        self.root, self.shown = root, shown or str(root)
        self.blocks: list[str | Table] = []
        self.problems: list[str] = []
        self.sources: dict[str, Source] = {}
        self.readme = readme_commands(root / "README.md")
        self.points: list[Point] = []
        self.raws: dict[str, dict[str, Raw]] = {}  # sweep -> task -> its raw-image row
        self.plots: dict[str, pathlib.Path] = {}  # task -> png, once written
        self.curves: list[Source] = []  # backbone manifests with a held-out curve
        self.realtime_runs: list[Source] = []  # `sparc demo` runs the real-time plot draws

    @property
    def tables(self) -> list[Table]:
        return [b for b in self.blocks if isinstance(b, Table)]

    # -- files ---------------------------------------------------------------------------
    def load(self, rel: str) -> Source:
        if rel not in self.sources:
            self.sources[rel] = Source(self.root, rel, self.shown)
        return self.sources[rel]

    def glob(self, pattern: str) -> list[str]:
        return sorted(p.relative_to(self.root).as_posix() for p in self.root.glob(pattern))

    def not_measured(self, error: ReportDataError) -> str:
        if not isinstance(error, NotMeasured) and str(error) not in self.problems:
            self.problems.append(str(error))
        return f"> **not measured**: {error}"

    def guarded(self, build: Callable[[], list[str | Table]]) -> list[str | Table]:
        """``build``'s blocks, or one "not measured" line if a file it reads is missing or
        malformed (the malformed ones also counted as problems)."""
        try:
            return build()
        except ReportDataError as e:
            return [self.not_measured(e)]

    def command(self, src: Source) -> str:
        argv = src.data.get("argv") if isinstance(src.data, dict) else None
        if isinstance(argv, list) and argv:
            return f"`{src.shown}`: `{shlex.join(str(a) for a in argv)}`"
        for patterns, command in self.readme:
            if any(_matches(src.rel, p) for p in patterns):
                return f"`{src.shown}`: `{command}` (from {self.shown}/README.md)"
        return f"`{src.shown}`: command not recorded"

    def commands(self, sources: list[Source]) -> str:
        return "Made by:\n\n" + "\n".join(f"- {self.command(s)}" for s in sources)

    # -- sections ------------------------------------------------------------------------
    def build(self) -> Report:
        self.section("Closed-loop success against bpp", self.closed_loop)
        self.section(f"bpp to reach {REACH:.0%} of raw-image success", self.reach)
        self.section("Codec latency per component (paper Table 2)", self.latency)
        self.section("Real time against lockstep", self.realtime)
        self.section("Constrained uplinks (`sparc bench link`)", self.link)
        self.section("Sweep speed (`sparc bench sweep`)", self.sweep_speed)
        self.section("Offline rate-distortion", self.rate_distortion)
        self.section("SPARC ablations (paper App. B)", self.ablations)
        self.section("Backbone ladder: held-out curve against training steps", self.backbones)
        self.section("Scripted experts", self.experts)
        return self

    def section(self, title: str, build: Callable[[], list[str | Table]]) -> None:
        self.blocks.append(f"## {title}")
        self.blocks += build()

    def raw_for(self, policy_hash: str) -> Source | None:
        """The lockstep, uncoded `sparc eval` report of this policy: eval_raw.json first."""
        candidates = ["eval_raw.json", *self.glob("eval_*.json"), *self.glob("rtc/*.json")]
        for rel in dict.fromkeys(candidates):
            try:
                src = self.load(rel)
            except NotMeasured:
                continue
            except ReportDataError as e:
                self.not_measured(e)
                continue
            d = src.data
            if (isinstance(d, dict) and d.get("weights_hash") == policy_hash
                    and d.get("codec") is None and not d.get("delay")
                    and isinstance(d.get("tasks"), dict)):
                return src
        return None

    def closed_loop(self) -> list[str | Table]:
        sweeps = self.glob("sweep*/sweep.json")
        if not sweeps:
            return [self.not_measured(NotMeasured(f"{self.shown}/sweep*/sweep.json: none"))]
        blocks: list[str | Table] = []
        for rel in sweeps:
            blocks += self.guarded(lambda rel=rel: self.sweep_table(rel))
        blocks += self.plot_blocks()
        return blocks

    def sweep_table(self, rel: str) -> list[str | Table]:
        src = self.load(rel)
        sweep = pathlib.PurePosixPath(rel).parent.as_posix()
        policy = src.items("policy_weights_hash", kind=str)
        raw = self.raw_for(policy)
        points = []
        for i, _ in enumerate(src.rows("rows")):
            lo, hi = src.interval(("rows", i), ".3f")
            points.append(Point(sweep, src.items("rows", i, "task", kind=str),
                                src.fig("rows", i, "family"), src.fig("rows", i, "codec"),
                                src.opt("rows", i, "mean_bpp", fmt=".4f"),
                                src.fig("rows", i, "success_rate", fmt=".3f"), lo, hi))
        self.points += points
        tasks = list(dict.fromkeys(p.task for p in points))
        families = list(dict.fromkeys(p.family.value for p in points))
        rows: list[list[Cell]] = []
        for task in tasks:
            rows.append(self.raw_row(sweep, raw, task))
            for i, p in sorted(((i, p) for i, p in enumerate(points) if p.task == task),
                               key=lambda ip: (families.index(ip[1].family.value),
                                               _bpp_key(ip[1]))):
                rows.append([(task,), (p.codec,), (p.family,),
                             (src.fig("rows", i, "successes"), "/",
                              src.fig("rows", i, "episodes")),
                             (p.rate,), (p.lo, "–", p.hi), (p.bpp,)])
        head = ["task", "codec", "family", "success", "rate", "Wilson 95 %", "mean bpp"]
        raw_note = (f"raw-image rows: `{raw.shown}` (the same policy, lockstep, no codec)"
                    if raw else f"no lockstep raw-image report of policy `{policy[:8]}`")
        sources = [src] + ([raw] if raw else [])
        return [f"### `{src.shown}`",
                f"Policy `{src.get('policy')}` (weights `{policy[:8]}`); {raw_note}.",
                Table(head, rows), self.commands(sources)]

    def raw_row(self, sweep: str, raw: Source | None, task: str) -> list[Cell]:
        if raw is None or not raw.has("tasks", task):
            return [(task,), ("raw frames",), ("not measured",), (None,), (None,), (None,),
                    (None,)]
        base = ("tasks", task)
        lo, hi = raw.interval(base, ".3f")
        r = Raw(raw, task, raw.fig(*base, "successes"), raw.fig(*base, "episodes"),
                raw.fig(*base, "success_rate", fmt=".3f"), lo, hi)
        self.raws.setdefault(sweep, {})[task] = r
        return [(task,), ("raw frames",), (None,), (r.k, "/", r.n), (r.rate,), (lo, "–", hi),
                (None,)]

    def plot_blocks(self) -> list[str]:
        tasks = list(dict.fromkeys(p.task for p in self.points))
        return [f"![{task}: success against bpp]({{plot:{task}}})" for task in tasks]

    def reach(self) -> list[str | Table]:
        if not self.points:
            return ["> **not measured**: no sweep to read (see above)."]
        blocks: list[str | Table] = [
            f"The lowest mean bpp of a point of the family whose success rate is at least "
            f"{REACH:.0%} of the raw-image success rate of the same policy and task, with the "
            f"point's codec setting, and that bpp over SPARC's: the lowest such bpp of "
            f"any SPARC family (a family named `{SPARC_PREFIX}…`: every SPARC ladder, with "
            f"or without a temporal prior, on any backbone)."]
        for sweep in dict.fromkeys(p.sweep for p in self.points):
            pts = [p for p in self.points if p.sweep == sweep]
            tasks = list(dict.fromkeys(p.task for p in pts))
            raws = self.raws.get(sweep, {})
            families = {p.family.value: p.family for p in pts}
            best = {(f, t): self.lowest(pts, f, t, raws.get(t)) for f in families for t in tasks}
            rows: list[list[Cell]] = [["raw success", *(
                (raws[t].k, "/", raws[t].n) if t in raws else ("not measured",)
                for t in tasks)]]
            sparc = {t: min((best[(f, t)] for f in families if f.startswith(SPARC_PREFIX)
                             and best[(f, t)] is not None), key=lambda p: p.bpp.value,
                            default=None) for t in tasks}
            for name, fam in families.items():
                row: list[Cell] = [(fam,)]
                for t in tasks:
                    p, ref = best[(name, t)], sparc[t]
                    if t not in raws:
                        row.append(("no raw-image success",))
                    elif p is None:
                        row.append(("not reached",))
                    else:
                        row.append((p.bpp, " (", computed("ratio", p.bpp, ref.bpp, fmt=".2f"),
                                    "×, `", p.codec, "`)") if ref else
                                   (p.bpp, " (`", p.codec, "`; SPARC not reached)"))
                rows.append(row)
            blocks += [f"### `{self.shown}/{sweep}`", Table(["family", *tasks], rows)]
        return blocks

    @staticmethod
    def lowest(points: list[Point], family: str, task: str, raw: Raw | None) -> Point | None:
        if raw is None:
            return None
        ok = [p for p in points if p.family.value == family and p.task == task
              and p.bpp is not None and p.rate.value >= REACH * raw.rate.value]
        return min(ok, key=lambda p: p.bpp.value, default=None)

    def latency(self) -> list[str | Table]:
        return self.guarded(self.latency_table)

    def latency_table(self) -> list[str | Table]:
        src = self.load("bench_codec.json")
        rows = src.rows("rows")
        stages = list(dict.fromkeys(k for r in rows if isinstance(r, dict) for k in r
                                    if k.startswith(("enc.", "dec."))))
        totals = [("encode_ms", "encode"), ("decode_ms", "decode"), ("total_ms", "total"),
                  ("total_time_vs_backbone", "total × backbone"), ("bpp", "bpp"),
                  ("peak_rss_mib", "peak MiB")]
        fmts = {"total_time_vs_backbone": ".2f", "bpp": ".4f", "peak_rss_mib": ".1f"}
        table_rows: list[list[Cell]] = []
        for size in dict.fromkeys(src.get("rows", i, "size") for i in range(len(rows))):
            for i in (i for i in range(len(rows)) if src.get("rows", i, "size") == size):
                table_rows.append([(src.fig("rows", i, "size"),), (src.fig("rows", i, "codec"),),
                                   (src.opt("rows", i, "mask_ratio", fmt="g"),),
                                   *((src.opt("rows", i, k, fmt=".2f"),) for k in stages),
                                   *((src.opt("rows", i, k, fmt=fmts.get(k, ".2f")),)
                                     for k, _ in totals)])
        head = ["size", "codec", "mask ratio", *(k.removesuffix("_ms") for k in stages),
                *(h for _, h in totals)]
        caption = (f"Model `{src.get('model')}` (weights `{src.get('weights_hash')}`), "
                   f"medians over `{src.get('repeats')}` frames of `{src.get('frames')}`, "
                   f"`{src.get('threads')}` torch thread(s), ms per frame; `peak MiB`: the "
                   f"`peak_rss_mib` the bench records (growth of the process's peak RSS "
                   f"over the row), – where not recorded.")
        return [caption, Table(head, table_rows), self.commands([src])]

    def realtime(self) -> list[str | Table]:
        blocks: list[str | Table] = ["### `sparc demo` (three daemons on Zenoh)"]
        blocks += self.guarded(self.demo_table)
        blocks += ["### Where the time goes: stages of one observation, per camera or "
                   "batched (`sparc demo`, p50 ms)"]
        blocks += self.guarded(self.stage_table)
        blocks += ["### Replayed delays (`sparc eval --delay`, as `sparc eval-table` lays "
                   "them out; success k/n [Wilson 95 %, in %])"]
        blocks += self.guarded(self.rtc_table)
        blocks += ["### The real-time queue on a step clock (`sparc eval --delay D --queue`, "
                   "each answer D steps late; success k/n [Wilson 95 %, in %])"]
        blocks += self.guarded(lambda: self.rtc_table("queue/*.json"))
        blocks += ["### Euler steps of the flow policy (`sparc eval --flow-steps`, lockstep; "
                   "success k/n [Wilson 95 %, in %])"]
        blocks += self.guarded(lambda: self.rtc_table("flow_steps/*.json"))
        blocks += ["### DAgger with the real-time robot (`sparc dagger --robot queue`: the "
                   "fine-tune against the policy it started from, lockstep and on the step "
                   "clock; success k/n [Wilson 95 %, in %])"]
        blocks += self.guarded(lambda: self.rtc_table("dagger/*.json"))
        return blocks

    def demo_table(self) -> list[str | Table]:
        rels = self.glob("demo_*.json") + self.glob("realtime*/*.json")
        if not rels:
            raise NotMeasured(f"{self.shown}/demo_*.json, {self.shown}/realtime*/*.json: none")
        rows, sources, notes = [], [], []
        for rel in rels:
            try:
                rows.append(self.demo_row(self.load(rel)))
            except ReportDataError as e:
                notes.append(self.not_measured(e))
                continue
            sources.append(self.load(rel))
        self.realtime_runs = [s for s in sources if _plotted_realtime(s)]
        head = ["file", "task", "mode", "control Hz", "aggregation", "extra ms", "committed",
                "in flight", "re-anchored", "looks", "guidance", "policy", "policy weights",
                "flow steps",
                "codec model", "codec weights", "success", "Wilson 95 %", "mean bpp",
                "end-to-end p50 ms", "answer delay p50 steps", "sim speed", "stalls"]
        if not rows:
            return notes
        plot = (["![real time: success against the extra latency, per robot method]"
                 "({plot:realtime_methods})"] if self.realtime_runs else [])
        return [Table(head, rows), *notes, *plot, self.commands(sources)]

    def realtime_cells(self) -> dict[tuple[str, str], dict[float, list[int]]]:
        """(task, line label) -> extra latency ms -> [successes, episodes]: a line for each
        policy, codec and robot method of the runs that record the served policy's
        weights, repeats of a cell pooled."""
        cells: dict[tuple[str, str], dict[float, list[int]]] = {}
        for src in self.realtime_runs:
            sim = src.data["sim"]
            codec = (src.data.get("codec") or {}).get("weights_hash") or "-"
            label = (f"{_robot_method(src)} (policy {src.data['policy_weights'][:8]}, codec "
                     f"{codec[:8]})")
            kn = cells.setdefault((sim["task"], label), {}).setdefault(
                float(sim["extra_latency_ms"]), [0, 0])
            kn[0] += int(src.data["summary"]["successes"])
            kn[1] += int(src.data["summary"]["episodes"])
        return cells

    def write_realtime_plot(self, directory: pathlib.Path, plt) -> None:
        """Success against ``--extra-latency-ms`` (`realtime_cells`), one panel a task."""
        cells = self.realtime_cells()
        tasks = list(dict.fromkeys(task for task, _ in cells))
        fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4.5), squeeze=False)
        colours: dict[str, Any] = {}
        for ax, task in zip(axes[0], tasks, strict=True):
            for (t, label), points in cells.items():
                if t != task:
                    continue
                xs = sorted(points)
                rates = [points[x][0] / points[x][1] for x in xs]
                lows, highs = zip(*(wilson_interval(*points[x]) for x in xs), strict=True)
                colour = colours.setdefault(label, plt.get_cmap("tab10")(len(colours) % 10))
                ax.errorbar(xs, rates, fmt="o-", color=colour, capsize=3, label=label,
                            yerr=[[max(0.0, r - lo) for r, lo in zip(rates, lows, strict=True)],
                                  [max(0.0, hi - r) for r, hi in zip(rates, highs, strict=True)]])
            ax.set(xlabel="extra latency on the action path, ms (--extra-latency-ms)",
                   ylabel="success rate (Wilson 95 %)", ylim=(-0.03, 1.03),
                   title=f"{task}: `sparc demo` in real time")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="best")
        fig.tight_layout()
        path = directory / "realtime_methods.png"
        fig.savefig(path, dpi=110, metadata={"Software": None})
        plt.close(fig)
        self.plots["realtime_methods"] = path

    def stage_table(self) -> list[str | Table]:
        """The demo's stage table (p50 per observation, all cameras) of the runs in
        ``batching/``: the same command before and after batching the cameras."""
        rels = self.glob("batching/*.json")
        if not rels:
            raise NotMeasured(f"{self.shown}/batching/*.json: none")
        sources = [self.load(rel) for rel in rels]
        stages = list(dict.fromkeys(k for s in sources
                                    for k in s.items("summary", "latency_ms")))
        rows = [[(src.name(),), (src.opt("sim", "run_mode"),),
                 (src.fig("summary", "episodes"),),
                 *((src.opt("summary", "latency_ms", k, "p50", fmt=".1f"),) for k in stages)]
                for src in sources]
        return [Table(["file", "mode", "episodes", *stages], rows), self.commands(sources)]

    @staticmethod
    def demo_row(src: Source) -> list[Cell]:
        lo, hi = src.interval(("summary",), ".3f")
        return [(src.name(),), (src.fig("sim", "task"),), (src.fig("sim", "run_mode"),),
                (src.opt("sim", "control_freq", fmt="g"),), (src.opt("sim", "aggregation"),),
                # – in files from before the demo recorded them (the file name says)
                (src.opt("sim", "extra_latency_ms", fmt="g"),), (src.opt("sim", "committed"),),
                (src.opt("sim", "max_in_flight"),), (src.opt("sim", "reanchor"),),
                (src.opt("sim", "look_before_grip"),), (src.opt("guidance"),),
                # – in files from before the demo recorded the served policy's hash
                (src.opt("policy"),), (src.opt("policy_weights"),),
                (src.opt("flow_steps"),), (src.opt("codec", "model"),),
                # one model id can ship with other weights (a retrain): the hash tells them apart
                (src.opt("codec", "weights_hash"),),
                (src.fig("summary", "successes"), "/", src.fig("summary", "episodes")),
                (lo, "–", hi), (src.opt("summary", "bpp", "mean", fmt=".4f"),),
                (src.opt("summary", "latency_ms", "end-to-end", "p50", fmt=".0f"),),
                (src.opt("summary", "answer_delay_steps", "p50", fmt=".0f"),),
                (src.opt("summary", "sim_speed", fmt=".2f"),),
                (src.opt("summary", "stalls"),)]

    def rtc_table(self, pattern: str = "rtc/*.json") -> list[str | Table]:
        """`sparc eval` reports matching ``pattern``, as `sparc eval-table` lays them out."""
        rels = self.glob(pattern)
        if not rels:
            raise NotMeasured(f"{self.shown}/{pattern}: none")
        reports, notes = [], []
        for rel in rels:
            try:
                src = self.load(rel)
                src.items("weights_hash", kind=str)
                for task in src.items("tasks"):
                    src.fig("tasks", task, "successes")
                    src.fig("tasks", task, "episodes")
            except ReportDataError as e:
                notes.append(self.not_measured(e))
                continue
            reports.append((src, src.data))
        if not reports:
            return notes
        columns, tasks, where = grid(reports)
        rows: list[list[Cell]] = []
        for task in tasks:
            row: list[Cell] = [(task,)]
            for col in columns:
                src = where.get((task, col))
                if src is None:
                    row.append((None,))
                    continue
                base = ("tasks", task)
                lo, hi = src.interval(base, ".0f", scale=100)
                row.append((src.fig(*base, "successes"), "/", src.fig(*base, "episodes"),
                            " [", lo, "–", hi, "]"))
            rows.append(row)
        rows.append([("file",), *((where[("file", c)].name(),) for c in columns)])
        return [Table(["task", *(heading(c) for c in columns)], rows), *notes,
                self.commands([s for s, _ in reports])]

    def sweep_speed(self) -> list[str | Table]:
        rels = self.glob("sweep_speed/*.json")
        if not rels:
            return [self.not_measured(NotMeasured(f"{self.shown}/sweep_speed/*.json: none"))]
        return self.guarded(lambda: self.speed_table(rels))

    def speed_table(self, rels: list[str]) -> list[str | Table]:
        srcs = sorted((self.load(rel) for rel in rels), key=lambda s: s.get("workers"))
        one = next((s for s in srcs if s.get("workers") == 1), None)
        rows: list[list[Cell]] = []
        for src in srcs:
            rate = src.fig("episodes_per_minute", fmt=".1f")
            base = one.fig("episodes_per_minute", fmt=".1f") if one else None
            rows.append([(src.name(),), (src.fig("workers"),), (src.fig("episodes_this_run"),),
                         (src.fig("wall_s_this_run", fmt=".1f"),), (rate,),
                         (computed("ratio", rate, base, fmt=".2f"), "×") if base else (None,)])
        return ["Episodes per minute of one sweep cell with 1 and with more worker processes "
                "(each episode one torch thread), and the speed-up over 1 worker:",
                Table(["file", "workers", "episodes", "wall s", "episodes / min",
                       "× 1 worker"], rows), self.commands(srcs)]

    def per_file(self, rels: list[str], missing: str,
                 build: Callable[[str], list[str | Table]]) -> list[str | Table]:
        """``build(rel)``'s blocks for each file (guarded), or one "not measured" line
        saying ``missing`` when there is none."""
        if not rels:
            return [self.not_measured(NotMeasured(missing))]
        blocks: list[str | Table] = []
        for rel in rels:
            blocks += self.guarded(lambda rel=rel: build(rel))
        return blocks

    def link(self) -> list[str | Table]:
        return self.per_file(self.glob("link/*.json"), f"{self.shown}/link/*.json: none",
                             self.link_tables)

    def link_tables(self, rel: str) -> list[str | Table]:
        src = self.load(rel)
        rows = src.rows("rows")
        head = ["codec", "mode", "uplink Mbit/s", "one-way ms", "loss %", "success",
                "Wilson 95 %", "obs→action p50 ms", "p95 ms", "stalls / steps",
                "uplink kbit/s used", "frames sent / received / dropped"]
        table: list[list[Cell]] = []
        for i in range(len(rows)):
            r = ("rows", i)
            lo, hi = src.interval(r, ".2f")
            table.append([
                (src.fig(*r, "codec"),), (src.fig(*r, "run_mode"),),
                (src.opt(*r, "bandwidth_mbit", fmt="g") or "unlimited",),
                (src.fig(*r, "delay_ms", fmt="g"),), (src.fig(*r, "loss_pct", fmt="g"),),
                (src.fig(*r, "successes"), "/", src.fig(*r, "episodes")), (lo, "–", hi),
                (src.opt(*r, "obs_to_action_p50_ms", fmt=".0f"),),
                (src.opt(*r, "obs_to_action_p95_ms", fmt=".0f"),),
                (src.fig(*r, "stalls"), " / ", src.fig(*r, "steps")),
                (src.opt(*r, "up_kbit_s", fmt=".1f"),),
                (src.fig(*r, "frames_sent"), " / ", src.fig(*r, "frames_received"), " / ",
                 src.fig(*r, "frames_dropped"))])
        blocks: list[str | Table] = [
            f"### `{src.shown}`",
            f"Every codec in real time (the 20 Hz wall clock, the async action queue) "
            f"through the relay's emulated uplink, and in lockstep on an unshaped one (its "
            f"reference); uplink kbit/s used: everything the robot side put on the link "
            f"(frames, observations, anything subscribed across it) over the episodes' wall "
            f"time. Shaper: `{src.get('shaper')}`.",
            Table(head, table)]
        blocks += self.thinnest_table(src)
        png = self.root / pathlib.PurePosixPath(rel).with_suffix(".png")
        if png.exists():  # the bench's own plot of the same rows
            self.plots[rel] = png
            blocks.append(f"![success and latency against the uplink]({{plot:{rel}}})")
        return [*blocks, self.commands([src])]

    def thinnest_table(self, src: Source) -> list[str | Table]:
        entries = src.items("thinnest", kind=list)
        families = {src.get("rows", i, "codec"): src.get("rows", i, "family")
                    for i in range(len(src.rows("rows")))}
        figs = [src.opt("thinnest", i, "thinnest_mbit", fmt="g") for i in range(len(entries))]
        sparc = {}
        for i, fig in enumerate(figs):
            key = (src.get("thinnest", i, "delay_ms"), src.get("thinnest", i, "loss_pct"))
            if fig is not None and str(families.get(src.get("thinnest", i, "codec"), "")
                                       ).startswith(SPARC_PREFIX):
                if key not in sparc or fig.value < sparc[key].value:
                    sparc[key] = fig
        rows: list[list[Cell]] = []
        for i, fig in enumerate(figs):
            t = ("thinnest", i)
            ref = sparc.get((src.get(*t, "delay_ms"), src.get(*t, "loss_pct")))
            rows.append([
                (src.fig(*t, "codec"),), (src.fig(*t, "delay_ms", fmt="g"),),
                (src.fig(*t, "loss_pct", fmt="g"),),
                (src.opt(*t, "lockstep_success_rate", fmt=".0f", scale=100),),
                (fig,) if fig is not None else ("none of the rates measured",),
                (src.opt(*t, "widest_failing_mbit", fmt="g"),),
                (computed("ratio", fig, ref, fmt=".2f"), "×") if fig is not None and ref
                else (None,)])
        return [f"The thinnest uplink from which up every measured rate keeps real-time "
                f"success within {src.get('within_points'):g} points of the codec's lockstep "
                f"success (`--bisect` adds rates between the thinnest passing and the widest "
                f"failing one), and that rate over the thinnest of a SPARC family "
                f"(`{SPARC_PREFIX}…`) at the same delay and loss:",
                Table(["codec", "one-way ms", "loss %", "lockstep success %",
                       "thinnest uplink Mbit/s", "widest failing Mbit/s", "× SPARC's"], rows)]

    def rate_distortion(self) -> list[str | Table]:
        rels = [r for r in ["eval_codec.json", *self.glob("rd/*.json")]
                if (self.root / r).exists()]
        return self.per_file(rels, f"{self.shown}/eval_codec.json, {self.shown}/rd/*.json: "
                             "none", self.rd_tables)

    def rd_tables(self, rel: str) -> list[str | Table]:
        src = self.load(rel)
        models = src.rows("models")
        head = ["codec", "model id", "family", "bpp", "PSNR dB", "PSNR at policy side",
                "action distortion", "chunk MSE", "mask ratio", "observations"]
        rows = [[(self.rd_label(src, i),), (src.opt("models", i, "model_id"),),
                 (self.rd_family(src, i),),
                 *self.rd_cells(src, ("models", i)),
                 (self.mean_of(src, ("models", i, "mask_ratio_per_camera"), ".2f"),),
                 (src.opt("models", i, "observations"),)] for i in range(len(models))]
        blocks: list[str | Table] = [
            f"### `{src.shown}`",
            "bpp: the coded image's bits per pixel, mean over cameras; action distortion: "
            "the policy's action loss on decoded frames less that on raw frames; chunk MSE: "
            "the chunk inferred from decoded frames against the one from raw frames; PSNR "
            "at policy side: both frames area-averaged to the policy's input side (64²), "
            "– where the file does not record it.",
            Table(head, rows)]
        per_task = [(i, task) for i in range(len(models)) if src.has("models", i, "per_task")
                    for task in src.items("models", i, "per_task")]
        if per_task:
            task_rows = [[(task,), (self.rd_label(src, i),),
                          *self.rd_cells(src, ("models", i, "per_task", task)),
                          (src.opt("models", i, "per_task", task, "observations"),)]
                         for i, task in sorted(per_task, key=lambda it: it[1])]
            blocks += ["Per task:", Table(["task", "codec", "bpp", "PSNR dB",
                                           "PSNR at policy side", "action distortion",
                                           "chunk MSE", "observations"],
                                          task_rows)]
        return [*blocks, self.commands([src])]

    @staticmethod
    def rd_label(src: Source, i: int) -> Figure:
        """The setting as asked for: its ``label`` (``--codec`` spec or model id), else (the
        format before classical codecs) its ``--model`` name."""
        for key in ("label", "model", "model_id"):
            if src.has("models", i, key):
                return src.fig("models", i, key)
        raise ReportDataError(f"{src.shown}: models[{i}] has no label, model or model_id")

    @staticmethod
    def rd_family(src: Source, i: int) -> Figure | None:
        if src.has("models", i, "family"):
            return src.fig("models", i, "family")
        if src.has("models", i, "model"):
            return computed("family", src.fig("models", i, "model"), fmt="")
        return None

    def rd_cells(self, src: Source, base: tuple) -> list[Cell]:
        psnr = (src.opt(*base, "psnr", fmt=".2f") if src.has(*base, "psnr")
                else self.mean_of(src, (*base, "psnr_per_camera"), ".2f"))
        return [(src.opt(*base, "bpp", fmt=".4f"),), (psnr,),
                (src.opt(*base, "psnr_policy_input", fmt=".2f"),),
                (src.opt(*base, "action_distortion", fmt="+.4f"),),
                (src.opt(*base, "chunk_mse", fmt=".5f"),)]

    @staticmethod
    def mean_of(src: Source, path: tuple, fmt: str) -> Figure | None:
        """The mean of a per-camera dict, or None where the file has none."""
        if not src.has(*path):
            return None
        keys = list(src.items(*path))
        return computed("mean", *(src.fig(*path, k, fmt=fmt) for k in keys), fmt=fmt)

    def ablations(self) -> list[str | Table]:
        return self.guarded(self.ablation_table)

    def ablation_table(self) -> list[str | Table]:
        src = self.load("ablations/ablations.json")
        rows = [[(src.fig("models", i, "model"),), (src.fig("models", i, "weights_hash"),),
                 *self.rd_cells(src, ("models", i)),
                 (self.mean_of(src, ("models", i, "mask_ratio_per_camera"), ".2f"),),
                 (src.opt("models", i, "observations"),)]
                for i in range(len(src.rows("models")))]
        return ["Each model as `--model` named it (the ablations' ids repeat: the weights "
                "hash tells them apart), offline as in the rate-distortion tables above, "
                "without the temporal prior.",
                Table(["model", "weights", "bpp", "PSNR dB", "PSNR at policy side",
                       "action distortion", "chunk MSE", "mask ratio", "observations"], rows),
                self.commands([src])]

    def backbones(self) -> list[str | Table]:
        return self.guarded(self.backbone_table)

    def backbone_table(self) -> list[str | Table]:
        rels = self.glob("backbone/*.json")
        if not rels:
            raise NotMeasured(f"{self.shown}/backbone/*.json: none")
        rows, sources = [], []
        for rel in rels:
            src = self.load(rel)
            src.rows("held_out_curve")
            last = ("held_out_curve", -1)
            side = src.get("how", "distortion_size") if src.has("how", "distortion_size") else 0
            rows.append([(src.name(),), (src.fig("how", "lmbda", fmt="g"),),
                         (src.fig("how", "distortion_size"),) if side else ("full",),
                         (src.fig(*last, "step"),), (src.opt("wall_s", fmt=".0f"),),
                         (src.fig(*last, "val_bpp", fmt=".4f"),),
                         (src.fig(*last, "val_psnr", fmt=".2f"),),
                         (src.opt(*last, f"val_psnr_{side}", fmt=".2f") if side else None,),
                         (src.opt("how", "policy_weight", fmt="g"),),
                         (src.opt(*last, "val_perception", fmt=".4f"),)])
            sources.append(src)
        self.curves = sources
        return ["Each point's zoo manifest: its trainer's held-out figures (estimated bpp, "
                "PSNR of the full frame, and PSNR at the side its distortion is measured "
                "at) at its last step; the plot shows them at every checkpoint. `wall s`: "
                "the run's wall time over all its resumes (– where not recorded). "
                "`distortion side`: "
                "frames area-averaged to that side before the MSE (the policy's input). "
                "`policy weight`: the weight of the policy's perception error in the "
                "distortion (`--policy-weight`), `perception` that error on the held-out "
                "frames (its camera tokens of the decoded frame against the raw frame's, "
                "relative; – where the run did not measure it; a fine-tune's curve starts "
                "with its starting rung's figure).",
                Table(["manifest", "λ", "distortion side", "steps", "wall s", "bpp", "PSNR",
                       "PSNR at side", "policy weight", "perception"], rows),
                "![backbone ladder: held-out curve against steps]({plot:backbone_curve})",
                self.commands(sources)]

    def write_backbone_plot(self, directory: pathlib.Path, plt) -> None:
        fig, (left, right, seen) = plt.subplots(1, 3, figsize=(14, 4))
        for i, src in enumerate(self.curves):  # one colour per run in every panel
            curve = src.get("held_out_curve")
            side = src.get("how").get("distortion_size") or 0
            steps = [c["step"] for c in curve]
            label = pathlib.PurePosixPath(src.rel).stem
            left.plot(steps, [c["val_bpp"] for c in curve], "o-", color=f"C{i}", label=label)
            key = f"val_psnr_{side}" if side else "val_psnr"
            right.plot(steps, [c.get(key, c["val_psnr"]) for c in curve], "o-", color=f"C{i}",
                       label=f"{label} ({f'at {side}²' if side else 'full size'})")
            measured = [c for c in curve if "val_perception" in c]
            if measured:
                seen.plot([c["step"] for c in measured], [c["val_perception"] for c in measured],
                          "o-", color=f"C{i}", label=label)
        left.set(xlabel="training step", ylabel="held-out bpp (estimated)", yscale="log")
        right.set(xlabel="training step", ylabel="held-out PSNR, dB")
        seen.set(xlabel="training step", ylabel="held-out perception error (policy's tokens)",
                 yscale="log")
        for ax in (left, right, seen):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        path = directory / "backbone_curve.png"
        fig.savefig(path, dpi=110, metadata={"Software": None})
        plt.close(fig)
        self.plots["backbone_curve"] = path

    def experts(self) -> list[str | Table]:
        blocks = self.guarded(self.experts_table)
        rels = self.glob("experts_delay/*.json")
        if rels:
            blocks += ["### Under a feedback delay (`sparc experts --gain G --delay D`)"]
            blocks += self.guarded(lambda: self.experts_delay_table(rels))
        return blocks

    def experts_delay_table(self, rels: list[str]) -> list[str | Table]:
        srcs = [self.load(rel) for rel in rels]
        entries = [(src, i) for src in srcs for i in range(len(src.rows("results")))]
        entries.sort(key=lambda e: (e[0].get("results", e[1], "task"),
                                    -e[0].get("results", e[1], "gain"),
                                    e[0].get("results", e[1], "delay")))
        rows = []
        for src, i in entries:
            r = ("results", i)
            task, *cells = self.expert_cells(src, r)
            rows.append([task, (src.fig(*r, "gain", fmt="g"),), (src.fig(*r, "delay"),),
                         *cells, (src.name(),)])
        return ["Each action applied `delay` control steps after the state it was computed "
                "from (a real-time robot's feedback delay); `gain` scales the expert's "
                "position and orientation gains (1: the deadbeat law of the shipped demos).",
                Table(["task", "gain", "delay (steps)", "success", "Wilson 95 %", "mean steps",
                       "horizon", "file"], rows), self.commands(srcs)]

    def experts_table(self) -> list[str | Table]:
        src = self.load("experts.json")
        rows = [self.expert_cells(src, ("results", i))
                for i, _ in enumerate(src.rows("results"))]
        return [Table(["task", "success", "Wilson 95 %", "mean steps", "horizon"], rows),
                self.commands([src])]

    @staticmethod
    def expert_cells(src: Source, r: tuple) -> list[Cell]:
        """Task, success, Wilson interval, mean steps and horizon of one `sparc experts` row."""
        lo, hi = src.interval(r, ".3f")
        return [(src.items(*r, "task", kind=str),),
                (src.fig(*r, "successes"), "/", src.fig(*r, "episodes")),
                (lo, "–", hi), (src.opt(*r, "mean_steps", fmt=".1f"),), (src.opt(*r, "horizon"),)]

    # -- output --------------------------------------------------------------------------
    def header(self) -> list[str]:
        machines = [f"`{s.shown}`: {s.data['machine']}"
                    + "".join(f", {k} {s.data[k]}" for k in ("torch", "threads")
                              if k in s.data)
                    for s in self.sources.values()
                    if isinstance(s.data, dict) and "machine" in s.data]
        commit, dirty = git_state(self.root)
        state = ("" if commit == "unknown" else
                 f"; `{self.shown}/` has uncommitted changes: {', '.join(dirty)}" if dirty
                 else f"; `{self.shown}/` as committed")
        return [
            "# Measured results",
            f"Generated by `sparc report` from the JSON files under `{self.shown}/` alone "
            f"(rerun it; do not edit this file). Every figure in a table is a value of one "
            f"of those files, or computed from such values (ratios, means, Wilson intervals "
            f"where a file has none).",
            "\n".join([
                f"- Results: commit `{commit}` (HEAD when this report was made{state}).",
                "- Machine: " + ("; ".join(machines) + ". The other files do not record theirs"
                                 if machines else "not recorded in the files")
                + f"; this report was made on `{platform.platform()}`.",
                "- Under each table, the command line that made its JSON (the file's own "
                f"`argv`, else {self.shown}/README.md's)."])]

    def markdown(self, out: pathlib.Path) -> str:
        blocks = []
        for b in [*self.header(), *self.blocks]:
            text = b.markdown() if isinstance(b, Table) else b
            for task, png in self.plots.items():
                text = text.replace(f"{{plot:{task}}}", os.path.relpath(png, out.parent))
            blocks.append(text)
        return "\n\n".join(blocks) + "\n"

    def write_plots(self, directory: pathlib.Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from server.codec_eval import _bpp_tick  # plain bpp ticks, as eval-codec's plot has

        directory.mkdir(parents=True, exist_ok=True)
        if self.curves:
            self.write_backbone_plot(directory, plt)
        if self.realtime_runs:
            self.write_realtime_plot(directory, plt)
        sweeps = list(dict.fromkeys(p.sweep for p in self.points))
        styles = ["o-", "s--", "^:", "D-."]
        for task in dict.fromkeys(p.task for p in self.points):
            fig, ax = plt.subplots(figsize=(7, 4.5))
            colours: dict[str, Any] = {}
            for s, sweep in enumerate(sweeps):
                style = styles[s % len(styles)]
                raw = self.raws.get(sweep, {}).get(task)
                if raw is not None:
                    ax.axhline(raw.rate.value, color="k", linestyle=style[1:],
                               label=f"raw frames ({raw.source.rel})")
                    ax.axhspan(raw.lo.value, raw.hi.value, color="k", alpha=0.06)
                pts = [p for p in self.points if p.sweep == sweep and p.task == task
                       and p.bpp is not None]
                for fam in dict.fromkeys(p.family.value for p in pts):
                    line = sorted((p for p in pts if p.family.value == fam),
                                  key=lambda p: p.bpp.value)
                    colour = colours.setdefault(fam, plt.get_cmap("tab10")(len(colours) % 10))
                    y = [p.rate.value for p in line]
                    ax.errorbar([p.bpp.value for p in line], y, fmt=style, color=colour,
                                capsize=3, label=f"{fam} ({sweep})",
                                yerr=[[max(0.0, p.rate.value - p.lo.value) for p in line],
                                      [max(0.0, p.hi.value - p.rate.value) for p in line]])
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(_bpp_tick)
            ax.xaxis.set_minor_formatter(_bpp_tick)
            ax.set_xlabel("mean bpp of the frames the policy saw")
            ax.set_ylabel("success rate (Wilson 95 %)")
            ax.set_ylim(-0.03, 1.03)
            ax.set_title(f"{task}: closed-loop success against bpp")
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=7, loc="lower right")
            fig.tight_layout()
            path = directory / f"success_vs_bpp_{task}.png"
            fig.savefig(path, dpi=110, metadata={"Software": None})
            plt.close(fig)
            self.plots[task] = path

    def write(self, out: pathlib.Path, plots: pathlib.Path) -> str:
        self.write_plots(plots)
        text = self.markdown(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        return text


def _plotted_realtime(src: Source) -> bool:
    """A real-time `sparc demo` run that names the policy it served (the plot groups by it)."""
    return (src.has("policy_weights") and src.has("sim", "run_mode")
            and src.get("sim", "run_mode") == "realtime" and src.has("sim", "extra_latency_ms"))


def _robot_method(src: Source) -> str:
    """The robot's handling of late chunks, in words, from the run's settings."""
    sim = src.data["sim"]
    parts = ["re-anchored" if sim.get("reanchor") else "chunks as they come"]
    if sim.get("look_before_grip"):
        parts.append("looks before gripping")
    if sim.get("hold_for_answer"):
        parts.append("holds for the answer")
    if src.data.get("guidance") not in (None, "none"):
        parts.append(f"{src.data['guidance'].upper()} guidance")
    n = sim.get("max_in_flight")
    parts.append("in flight as needed" if n == 0 else f"{n} in flight")
    return ", ".join(parts)


def _bpp_key(p: Point) -> tuple[bool, float]:
    return (p.bpp is None, p.bpp.value if p.bpp is not None else 0.0)


def git_state(root: pathlib.Path) -> tuple[str, list[str]]:
    """HEAD's short hash ("unknown" outside a git checkout) and the files under ``root``
    that differ from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                              capture_output=True, text=True, check=False)
        status = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=root,
                                capture_output=True, text=True, check=False)
    except OSError as e:  # no git on this machine
        log.warning("git: %s; the results' commit is unknown", e)
        return "unknown", []
    if head.returncode != 0:
        return "unknown", []
    return head.stdout.strip(), [line[3:] for line in status.stdout.splitlines()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", type=pathlib.Path, default=pathlib.Path("results"),
                        help="the folder of committed JSON results")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("docs/RESULTS.md"),
                        help="the markdown to write")
    parser.add_argument("--plots", type=pathlib.Path, default=None,
                        help="where the plots go (default: results/ beside --out)")


def run(args: argparse.Namespace) -> int:
    if not args.results.is_dir():
        raise ConfigError(f"--results {args.results}: no such folder")
    plots = args.plots or args.out.parent / "results"
    report = Report(args.results).build()
    report.write(args.out, plots)
    print(f"wrote {args.out} and {len(report.plots)} plot(s) under {plots}")
    for problem in report.problems:
        print(f"sparc report: {problem}", file=sys.stderr)
    return 1 if report.problems else 0
