"""`sparc bench codec` on the shipped SPARC model: real bytes, masked rows code fewer
symbols, coded bytes track the entropy model's estimate, JSON and plot are written."""

import argparse
import json

import pytest

from codec.bench import add_arguments, run


def test_bench_writes_rows_that_follow_the_mask(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out, png = tmp_path / "bench.json", tmp_path / "bench.png"
    args = parser.parse_args(["--model", "sparc-pq1-q1", "--sizes", "128", "--ratios", "0", "0.5",
                              "--repeats", "2",
                              "--warmup", "0", "--threads", "1", "--json", str(out),
                              "--plot", str(png)])
    assert run(args) == 0
    result = json.loads(out.read_text())
    rows = {(r["codec"], r["mask_ratio"]): r for r in result["rows"]}
    assert set(rows) == {("backbone", None), ("sparc", 0.0), ("sparc", 0.5)}
    plain, half = rows[("backbone", None)], rows[("sparc", 0.5)]
    assert plain["coded_symbols"] == plain["total_symbols"]
    assert half["coded_symbols"] == pytest.approx(0.5 * half["total_symbols"], abs=1)
    assert half["latent_bytes"] < plain["latent_bytes"]
    # Unmasked rows are checked against -log2 p; masked ones have no such estimate.
    assert 0.9 < plain["bytes_vs_estimate"] < 1.25
    assert "bytes_vs_estimate" not in half
    assert png.stat().st_size > 0
    assert "b/est" in capsys.readouterr().out


def test_a_temporal_model_is_timed_with_and_without_its_prior(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "bench.json"
    args = parser.parse_args(["--model", "sparc-temporal-pq1-q1", "--sizes", "128", "--ratios",
                              "0.5", "--repeats", "3", "--warmup", "1", "--threads", "1",
                              "--json", str(out)])
    assert run(args) == 0
    rows = {r["codec"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"backbone", "backbone+temporal", "sparc", "sparc+temporal"}
    for name in ("backbone", "sparc"):
        plain, temporal = rows[name], rows[name + "+temporal"]
        assert temporal["coded_symbols"] == plain["coded_symbols"]  # same symbols ...
        assert temporal["latent_bytes"] < plain["latent_bytes"]  # ... for fewer bytes
    assert "bytes_vs_estimate" not in rows["backbone+temporal"]
