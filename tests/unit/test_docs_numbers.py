"""Every figure the docs quote comes from a file a script regenerates, and equals it.

* docs/design_report.md is written by benchmarks/design_report.py together with docs/design_report.json,
  which lists every numeric token of the markdown: the two must agree token by token;
* README.md, docs/theory.md and docs/sweeps.md quote figures listed in docs/claims.json
  (benchmarks/docs_claims.py): each quote must appear verbatim in its document, and each design figure
  it was formatted from must still equal the one in design_report.json;
* README.md and docs/native.md quote the timing figures of docs/timings.json, one section per benchmark
  (bench_native.py, bench_main_job.py, bench_sweep.py with ``--json docs/timings.json``; benchmarks/timings.py):
  each quote must appear verbatim in its document.
"""
import importlib.util
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _numbers_in():
    spec = importlib.util.spec_from_file_location("design_report_script", ROOT / "benchmarks" / "design_report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.numbers_in


def report_mismatches(markdown: str, generated: list) -> list:
    """Positions where the numbers of ``markdown`` differ from the generated list (empty: they agree)."""
    got = _numbers_in()(markdown)
    bad = [(i, a, b) for i, (a, b) in enumerate(zip(got, generated)) if a != b]
    if len(got) != len(generated):
        bad.append(("count", len(got), len(generated)))
    return bad


def claim_problems(claims, read) -> list:
    return [f"{c['doc']}: does not quote {c['quote']!r} ({c['what']})" for c in claims if c["quote"] not in read(c["doc"])]


def test_design_report_numbers_equal_the_generated_file():
    md = (ROOT / "docs" / "design_report.md").read_text()
    gen = json.loads((ROOT / "docs" / "design_report.json").read_text())["numbers"]
    assert report_mismatches(md, gen) == []


def test_quoted_claims_appear_in_their_documents():
    claims = json.loads((ROOT / "docs" / "claims.json").read_text())["claims"]
    assert claims
    assert claim_problems(claims, lambda d: (ROOT / d).read_text()) == []


def test_the_checks_fail_when_a_quoted_figure_differs():
    md = (ROOT / "docs" / "design_report.md").read_text()
    gen = json.loads((ROOT / "docs" / "design_report.json").read_text())["numbers"]
    m = re.search(r"\| 10 \| design \| 10 \| ([0-9.]+) \|", md)
    assert m, "the margins table of the default at N = 10 is missing"
    changed = md[:m.start(1)] + str(float(m.group(1)) * 1.5) + md[m.end(1):]
    assert report_mismatches(changed, gen)
    claims = json.loads((ROOT / "docs" / "claims.json").read_text())["claims"]
    c = claims[0]
    text = (ROOT / c["doc"]).read_text().replace(c["quote"], c["quote"].replace("e-", "0e-", 1) + "x")
    assert claim_problems([c], lambda d: text)


def test_quoted_timings_appear_in_their_documents():
    doc = json.loads((ROOT / "docs" / "timings.json").read_text())
    claims = [c for sec in doc["sections"].values() for c in sec["claims"]]
    assert {"bench_native", "bench_main_job", "bench_sweep"} <= set(doc["sections"])
    assert claims
    assert claim_problems(claims, lambda d: (ROOT / d).read_text()) == []
