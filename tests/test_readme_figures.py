"""Every performance figure the README quotes links to the docs/RESULTS.md section that
holds it, and every such link lands on a heading there.

A figure is a number with a unit of measurement (bpp, ms, %, dB, Mbit/s, episodes/min,
a ratio such as 3.03×) or a success count such as 25/30. Fenced code, inline code
(command lines, settings such as ``--sizes 128``) and link targets are not prose and are
left out; sizes (128²), versions and dates carry none of those units. The unit a figure
must be linked within is the sentence, the bullet's sentence or the table row it is in.
"""

from __future__ import annotations

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS_MD = "docs/RESULTS.md"

# Figures with a unit that are settings, not measurements: each snippet (as it stands
# in the README's prose) and why. A snippet no longer in the README fails the test, so
# the list cannot go stale.
SETTINGS = {
    "(20 % unmasked)": "the share of unmasked frames in the temporal prior's training data",
    "uplink of 1 Mbit/s and 100 ms": "the link bench's --quick settings",
}

_UNIT = (r"(?:bpp|ms|%|dB|[kMG]bit/s|[kKMG]i?B/s|episodes/min|frames/s|fps)"
         r"(?![A-Za-z0-9])")
FIGURE = re.compile(
    r"\d(?:[\d.,]*\d)?\s?" + _UNIT  # 0.041 bpp, 293 ms, 75 %, 24.8 dB, 1 Mbit/s
    + r"|(?<![\w/.-])\d+(?:\s?[–-]\s?\d+)?/\d+(?![\w/-]|\.\d)"  # 25/30, 13–17/20, not dates
    + r"|\d(?:\.\d+)?\s?×(?!\s?\d)"  # 3.03×, not 12 × 3
    + r"|\d(?:\.\d+)?\s?→\s?[+-]?\d[\d.]*"  # a change: 0.100 → 0.086
)
_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1", re.S)
_COMMENT = re.compile(r"<!--.*?-->", re.S)
_INLINE_LINK = re.compile(r"\[((?:[^\[\]]|\[[^\]]*\])*)\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_REF_LINK = re.compile(r"\[((?:[^\[\]]|\[[^\]]*\])*)\]\[([^\]]*)\]")
_REF_DEF = re.compile(r"^ {0,3}\[([^\]]+)\]:\s*(\S+).*$", re.M)
_SENTENCE_END = re.compile(r"(?<=[.!?])[)\]*_]*\s+(?=[A-Z(*`\[_\"“])")
_ABBREVIATIONS = ("e.g.", "i.e.", "App.", "Fig.", "Eq.", "al.", "vs.", "cf.", "No.", "Sec.")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, inline code marks and punctuation gone,
    spaces as hyphens."""
    text = _INLINE_LINK.sub(r"\1", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _FENCE.sub("", markdown).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def _blocks(markdown: str) -> list[str]:
    """Paragraphs, bullets and table rows of the prose, each joined onto one line."""
    text = _COMMENT.sub("", _FENCE.sub("", markdown))
    blocks, current = [], []
    for line in text.splitlines():
        stripped = line.strip()
        starts = stripped.startswith(("|", "#")) or re.match(r"^([-*+]|\d+\.)\s", stripped)
        if not stripped or starts or _REF_DEF.match(line):
            if current:
                blocks.append(" ".join(current))
            current = []
            if stripped.startswith(("|", "#")):
                blocks.append(stripped)
            elif starts:
                current = [stripped]
            continue
        current.append(stripped)
    if current:
        blocks.append(" ".join(current))
    return blocks


def _sentences(block: str) -> list[str]:
    if block.startswith("|"):
        return [block]  # a table row is one unit
    out, start = [], 0
    for m in _SENTENCE_END.finditer(block):
        if block[:m.start()].endswith(_ABBREVIATIONS):
            continue
        out.append(block[start:m.start()])
        start = m.end()
    out.append(block[start:])
    return out


def _targets(unit: str, refs: dict[str, str]) -> list[str]:
    targets = [m.group(2) for m in _INLINE_LINK.finditer(unit)]
    for m in _REF_LINK.finditer(unit):
        label = (m.group(2) or m.group(1)).lower()
        if label in refs:
            targets.append(refs[label])
    return targets


def _is_results(target: str) -> bool:
    return target.split("#")[0].removeprefix("./") == RESULTS_MD


def _prose(unit: str) -> str:
    """What a reader reads as figures: link text kept, targets and inline code gone."""
    unit = _REF_LINK.sub(r"\1", _INLINE_LINK.sub(r"\1", unit))
    for snippet in SETTINGS:
        unit = unit.replace(snippet, " ")
    return _CODE.sub(" ", unit)


def unlinked_figures(markdown: str) -> list[tuple[str, list[str]]]:
    """(sentence, its figures) for each unit that quotes figures and links nowhere in
    docs/RESULTS.md."""
    refs = {m.group(1).lower(): m.group(2) for m in _REF_DEF.finditer(markdown)}
    found = []
    for block in _blocks(markdown):
        for unit in _sentences(block):
            figures = FIGURE.findall(_prose(unit))
            if figures and not any(_is_results(t) for t in _targets(unit, refs)):
                found.append((unit, figures))
    return found


def results_links(markdown: str) -> list[str]:
    refs = {m.group(1).lower(): m.group(2) for m in _REF_DEF.finditer(markdown)}
    text = _FENCE.sub("", markdown)
    links = [m.group(2) for m in _INLINE_LINK.finditer(text)] + list(refs.values())
    return [t for t in links if _is_results(t)]


def test_every_readme_figure_links_to_results_md():
    bad = unlinked_figures(README.read_text())
    assert not bad, "figures without a link to docs/RESULTS.md:\n" + "\n".join(
        f"  {figs}: {unit[:160]}" for unit, figs in bad)


def test_every_link_to_results_md_lands_on_a_heading():
    have = anchors((ROOT / RESULTS_MD).read_text())
    links = results_links(README.read_text())
    assert links, "the README links nowhere into docs/RESULTS.md"
    missing = [t for t in links if "#" in t and t.split("#", 1)[1] not in have]
    assert not missing, f"anchors not among docs/RESULTS.md's headings: {missing}"


def test_settings_listed_as_exempt_are_still_in_the_readme():
    prose = " ".join(_blocks(README.read_text()))
    assert [s for s in SETTINGS if s not in prose] == []


@pytest.mark.parametrize("line", [
    "It codes 0.041 bpp on PickPlaceCan.",
    "Lift keeps 18/20 in real time.",
    "In real time Lift keeps 18/20.",
    "| `sparc-q3` | 22/30 at 0.090 bpp |",
    "- an action chunk comes back after 293 ms, masking 75 % of the entries.",
    "SPARC needs 0.51× the bits of H.264 and 22.8 dB. Raw frames need 1.2 Mbit/s.",
    "Linked elsewhere: 0.13 bpp ([`docs/ARCHITECTURE.md`](docs/ARCHITECTURE.md)).",
])
def test_an_unlinked_figure_fails(line):
    assert unlinked_figures(line)


@pytest.mark.parametrize("line", [
    "It codes 0.041 bpp ([results](docs/RESULTS.md#offline-rate-distortion)).",
    "Lift keeps 18/20 in real time ([demo][demo]).\n\n[demo]: docs/RESULTS.md#x",
    "| [`sparc-q3`](docs/RESULTS.md#x) | 22/30 at 0.090 bpp |",
    "One 128² frame from torch 2.13.0 on 2026-12-16, or 12 observations × 3 cameras.",
    "Run `sparc bench codec --sizes 128 256 --ratios 0 0.5` or `--loss-pct 2`.",
    "```bash\nsparc bench link --bandwidth-mbit 1 --delay-ms 100   # 5 %\n```",
    "Paths such as `results/demo_realtime*.json` and 12/16/2026 are not figures.",
    "A 2.2 M-parameter policy on 64² frames at 20 Hz, about 2.3 GB of data.",
])
def test_what_is_not_a_figure_or_is_linked_passes(line):
    assert unlinked_figures(line) == []


def test_sentences_split_so_a_link_covers_only_its_own():
    text = ("The backbone codes 0.183 bpp ([r](docs/RESULTS.md#a)). SPARC codes 0.081 bpp "
            "on the same frames (App. B, e.g. Lift).")
    assert [figs for _, figs in unlinked_figures(text)] == [["0.081 bpp"]]


def test_slugs_are_githubs():
    assert slug("bpp to reach 95% of raw-image success") == "bpp-to-reach-95-of-raw-image-success"
    assert slug("`results/sweep_shipped/sweep.json`") == "resultssweep_shippedsweepjson"
    assert slug("Codec latency per component (paper Table 2)") == (
        "codec-latency-per-component-paper-table-2")
    assert anchors("## A\n\n## A\n") == {"a", "a-1"}
