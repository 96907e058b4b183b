"""docs/timings.json: the timing figures README.md and docs/native.md quote, one section per benchmark.

A benchmark run with ``--json docs/timings.json`` replaces its own section (the others are kept): the
command, the date, the load average, what it measured and the quotes the documents make of it, each
formatted here from the measured value. tests/unit/test_docs_numbers.py checks that every quote appears
verbatim in its document, as for docs/claims.json (benchmarks/docs_claims.py).
"""
import json
import os
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT = os.path.join(ROOT, "docs", "timings.json")


def update_section(path: str, section: str, measured: dict, command: str, claims=()) -> None:
    """Update ``section`` of the timing file at ``path`` (created if missing): the parts in ``measured``
    replace the stored ones (a run of some parts keeps the others, each with the command, date and load
    average of the run that measured it); ``claims``: (doc, quote, what) triples, or a function of all the
    section's measured parts returning them."""
    doc = {"generated_by": "the benchmarks named in each section, with --json docs/timings.json", "sections": {}}
    if os.path.exists(path):
        with open(path) as f:
            doc = json.load(f)
    sec = doc["sections"].get(section, {})
    parts = dict(sec.get("measured", {}))
    runs = dict(sec.get("runs", {}))
    run = {"command": command, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "load_average_at_end": [round(x, 2) for x in os.getloadavg()]}
    for part, value in measured.items():
        parts[part] = value
        runs[part] = run
    quotes = claims(parts) if callable(claims) else claims
    doc["sections"][section] = {"runs": runs, "measured": parts,
                                "claims": [{"doc": d, "quote": q, "what": w} for d, q, w in quotes]}
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
    for d, q, w in quotes:
        print(f"   {d}: {q!r}  ({w})")


def all_claims(path: str = DEFAULT) -> list:
    """Every claim of every section: dicts with doc, quote, what and the section's name."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        doc = json.load(f)
    return [dict(c, section=name) for name, sec in doc["sections"].items() for c in sec["claims"]]
