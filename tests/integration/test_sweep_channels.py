"""The delay/gain robustness sweep (issue 21): the shipped file, and its quick variant on 2 workers.

The quick variant keeps the shipped file's designs, channels and impedance rule and shrinks the axes; the
verdicts come from the eigenvalues of the co-simulated loop, and the co-simulated subset must agree.
"""
import json
import os
import re
import tomllib

import pytest

from orchestrator.commands.sweep import run_sweep, sample_scenario_text
from orchestrator.spec.sweep import SweepError, load_sweep, parse_sweep

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIPPED = os.path.join(ROOT, "scenarios", "robustness_delay_gain.toml")
BASE = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")


def quick_text():
    """The shipped sweep with delays {0, 20 ms}, N = 10, two gain draws (plus the nominal one), 30 s runs."""
    text = open(SHIPPED).read()
    text = text.replace('scenario = "closed_loop_step.toml"', f'scenario = "{BASE}"')
    text = re.sub(r"(?m)^delay = .*$", "delay = [0.0, 0.02]", text)
    text = re.sub(r"(?m)^N = .*$", "N = [10]", text)
    text = re.sub(r"(?m)^samples = .*$", "samples = 2", text)
    text = re.sub(r"(?m)^stop_time = .*$", "stop_time = 30.0", text)
    text = re.sub(r"(?m)^step_size = .*$", "step_size = 0.02", text)
    text = re.sub(r"(?m)^check_subset = .*$", "check_subset = 8", text)
    return text


def test_shipped_sweep_is_valid():
    spec = load_sweep(SHIPPED)
    names = {a.name for a in spec.axes}
    assert {"delay", "N", "bond_kind", "g_1", "g_2", "g_3"} <= names
    assert spec.channels == ["actuator_1", "actuator_2", "actuator_3"]
    delays = sorted({s.channel["delay"] for s in spec.samples})
    assert delays[0] == 0.0 and delays[-1] == pytest.approx(0.02)
    assert sorted({s.mesh for s in spec.samples}) == [10, 20, 40]
    nominal = [s for s in spec.samples if all(s.unit[f"g_{i}"] == 1.0 for i in (1, 2, 3))]
    assert len(nominal) == len(spec.samples) // 21


@pytest.mark.parametrize("change,message", [
    ("delay = [0.0, 0.0125]", r"axes.*must be a multiple of the step size 0.005 s \(0, 0.005, 0.01"),
    ("bond_kind = [\"direct\", \"tlm\"]", r"axes.bond_kind.values\[2\].*must be one of direct, wave"),
    ("N = [10, 0]", r"axes.N.values\[2\].*integer >= 1"),
])
def test_channel_axes_are_validated(tmp_path, change, message):
    text = quick_text()
    key = change.split(" = ")[0]
    text = re.sub(rf"(?m)^{key} = .*$", change, text)
    text = text.replace("step_size = 0.02", "step_size = 0.005")
    with pytest.raises(SweepError, match=message):
        parse_sweep(str(tmp_path / "bad.toml"), text)


def test_unknown_channel_bond_is_reported(tmp_path):
    text = quick_text().replace('channels = ["actuator_1", "actuator_2", "actuator_3"]', 'channels = ["nope"]')
    with pytest.raises(SweepError, match="channels.*bond 'nope' is not a bond of the base scenario"):
        parse_sweep(str(tmp_path / "bad.toml"), text)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    d = tmp_path_factory.mktemp("delay_gain")
    path = d / "quick.toml"
    path.write_text(quick_text())
    spec = load_sweep(str(path))
    out = str(d / "out")
    return spec, out, run_sweep(spec, out, workers=2, progress=False)


def test_quick_sweep_separates_designs_as_predicted(quick):
    spec, out, summary = quick
    assert summary["complete"] and summary["failed"] == 0, summary["failures"]
    with open(os.path.join(out, "records.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    assert all(r["eig_method"] == "sampled" for r in recs)
    # every co-simulated sample is the recursion of its predicted loop map (so it has the map's eigenvalues) ...
    # (co-simulated: a prediction error; the record's own verdict may be undecided, stable_cosim None)
    cos = [r for r in recs if r.get("prediction_error") is not None]
    assert len(cos) >= 4 and all(r["prediction_error"] <= 1e-8 for r in cos)
    pc = summary["prediction_vs_cosim"]
    assert pc["checked"] == pc["agree"] == len(cos)
    # ... and its verdict from the record agrees with the eigenvalues wherever the record can decide
    checked = [r for r in cos if r.get("cosim_decisive")]
    assert checked and all(r["stable_cosim"] == r["stable_eigen"] for r in checked)
    assert summary["eigen_vs_cosim"]["agree"] == summary["eigen_vs_cosim"]["checked"] == len(checked)
    # verdicts per design: at least two designs differ on some sample (paired by their axis values)
    verdict = {}
    for r in recs:
        key = tuple(sorted((k, v) for k, v in r.items() if k.startswith("axis:")))
        verdict.setdefault(key, {})[r["design"]] = r["stable"]
    differ = [k for k, v in verdict.items() if len(set(v.values())) > 1]
    labels = [lab for lab, _ in spec.designs]
    assert differ, f"no sample separates the designs {labels}"
    # the wave bonds keep the passive design stable at 20 ms where the direct bonds do not
    by = {(r["design"], r["axis:bond_kind"], r["axis:delay"]): r for r in recs
          if all(r[f"axis:g_{i}"] == 1.0 for i in (1, 2, 3))}
    assert by["passive", "direct", 0.02]["stable"] is False
    assert by["passive", "wave", 0.02]["stable"] is True
    assert {"stability_delay_map.png", "gain_robustness.png"} <= set(summary["files"])
    maps = summary["channel_maps"]
    assert maps["passive/wave"]["nominal_gains"][0]["stable"] is True


def test_quick_sweep_sample_reruns_as_a_scenario(quick):
    spec, out, _ = quick
    with open(os.path.join(out, "records.jsonl")) as f:
        rec = next(r for r in map(json.loads, f) if r["axis:bond_kind"] == "wave" and r["axis:delay"] > 0)
    sample = next(s for s in spec.samples if s.key == rec["key"])
    data = tomllib.loads(sample_scenario_text(spec, sample, rec))
    bonds = {b["name"]: b for b in data["bonds"]}
    assert bonds["actuator_2"]["kind"] == "wave" and bonds["actuator_2"]["delay"] == pytest.approx(0.02)
    assert bonds["actuator_2"]["impedance"] == pytest.approx(rec["impedances"]["actuator_2"])
    assert data["units"]["beam"]["parameters"]["g_1"] == rec["axis:g_1"]
