"""FMU metadata (issue 11): SI base units, descriptions that agree with units, the default experiment of
the shipped scenario, documentation and licence inside each FMU, suite-specific model identifiers, log
categories that match the status, and checksum files that verify with ``sha256sum -c``."""
import os
import re
import shutil
import subprocess
import tomllib
import xml.etree.ElementTree as ET
import zipfile

import pytest

from fmus.parameters import PlantParameters
from fmus.packaging.build import build_fmus
from orchestrator.cli import main

from .test_guards import probe

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NAMES = ["Beam", "BeamClamped", "Object", "Controller"]
IDENTIFIERS = {"Beam": "TimoshenkoBeam", "BeamClamped": "TimoshenkoBeamClamped", "Object": "TimoshenkoObject",
               "Controller": "TimoshenkoController"}

#: SI exponents of the symbols a unit name is made of (N = kg.m/s2, J = N.m, W = J/s); rad is kept
SYMBOLS = {"kg": {"kg": 1}, "m": {"m": 1}, "s": {"s": 1}, "rad": {"rad": 1}, "N": {"kg": 1, "m": 1, "s": -2},
           "J": {"kg": 1, "m": 2, "s": -2}, "W": {"kg": 1, "m": 2, "s": -3}}


def parse_unit(name):
    """SI exponents of a unit name such as 'N.m.s/rad' or 'kg.m2/s' (an independent check of BaseUnit)."""
    if name == "1":   # dimensionless (the actuator gains)
        return {}
    out = {}
    num, _, den = name.partition("/")
    for part, sign in ((num, 1), (den, -1)):
        for factor in filter(None, part.split(".")):
            sym, power = re.fullmatch(r"([A-Za-z]+)(-?\d*)", factor).groups()
            for base, e in SYMBOLS[sym].items():
                out[base] = out.get(base, 0) + sign * e * int(power or 1)
    return {k: v for k, v in out.items() if v}


def model_description(fmu_dir, name):
    with zipfile.ZipFile(f"{fmu_dir}/{name}.fmu") as z:
        return ET.fromstring(z.read("modelDescription.xml"))


@pytest.mark.parametrize("name", NAMES)
def test_every_unit_has_si_base_unit_matching_its_name(fmu_dir, name):
    root = model_description(fmu_dir, name)
    declared = {}
    for u in root.find("UnitDefinitions"):
        base = u.find("BaseUnit")
        assert base is not None, u.get("name")
        declared[u.get("name")] = {k: int(v) for k, v in base.attrib.items() if k not in ("factor", "offset")}
        assert float(base.get("factor", 1)) == 1 and float(base.get("offset", 0)) == 0
    for unit, exps in declared.items():
        assert exps == parse_unit(unit), unit
    used = {r.get("unit") for r in root.iter("Real") if r.get("unit")}
    assert used == set(declared)


@pytest.mark.parametrize("name", NAMES)
def test_every_description_states_its_variables_unit(fmu_dir, name):
    root = model_description(fmu_dir, name)
    for sv in root.iter("ScalarVariable"):
        real = sv.find("Real")
        unit = real.get("unit") if real is not None else None
        stated = re.findall(r"\[([A-Za-z0-9./]+)\]", sv.get("description", ""))
        if unit is None:
            assert stated == [], sv.get("name")
        else:
            assert set(stated) == {unit}, (sv.get("name"), unit, sv.get("description"))
        if sv.get("causality") == "input" or (sv.get("causality") == "output"
                                              and sv.get("name") not in ("H", "E_diss", "q_1", "q_2")):
            assert "power into the unit is positive" in sv.get("description"), sv.get("name")
        if sv.get("causality") == "parameter":
            assert "range" in sv.get("description"), sv.get("name")


def test_port_units_of_the_torque_ports(fmu_dir):
    units = {}
    for name in ("Beam", "Controller"):
        for sv in model_description(fmu_dir, name).iter("ScalarVariable"):
            if sv.find("Real") is not None:
                units[f"{name}.{sv.get('name')}"] = sv.find("Real").get("unit")
    assert units["Beam.tau_1"] == units["Controller.u_1"] == "N.m/m"      # torque per unit length
    assert units["Beam.y_1"] == units["Controller.y_1"] == "m.rad/s"      # integral of w over the interval
    # tau * y is a power: N.m/m * m.rad/s = W (rad counted as dimensionless)
    p = parse_unit("N.m/m")
    for k, v in parse_unit("m.rad/s").items():
        p[k] = p.get(k, 0) + v
    p.pop("rad")
    assert {k: v for k, v in p.items() if v} == parse_unit("W")


@pytest.mark.parametrize("name", NAMES)
def test_default_experiment_is_the_shipped_scenario(fmu_dir, name):
    with open(os.path.join(ROOT, "scenarios", "closed_loop_step.toml"), "rb") as f:
        sim = tomllib.load(f)["simulation"]
    de = model_description(fmu_dir, name).find("DefaultExperiment")
    assert float(de.get("startTime")) == 0.0
    assert float(de.get("stopTime")) == sim["stop_time"] and float(de.get("stepSize")) == sim["step_size"]


@pytest.mark.parametrize("name", NAMES)
def test_documentation_licence_and_model_identifier(fmu_dir, name):
    with zipfile.ZipFile(f"{fmu_dir}/{name}.fmu") as z:
        names = z.namelist()
        doc = z.read("documentation/index.html").decode()
        lic = z.read("documentation/licenses/LICENSE.txt").decode()
    with open(os.path.join(ROOT, "LICENSE")) as f:
        assert lic == f.read() and lic.startswith("MIT License")
    root = model_description(fmu_dir, name)
    ident = root.find("CoSimulation").get("modelIdentifier")
    assert ident == IDENTIFIERS[name] == root.get("modelName")
    assert f"binaries/linux64/{ident}.so" in names
    assert PlantParameters().fingerprint() in doc and "power into the unit is positive" in doc
    for sv in root.iter("ScalarVariable"):
        assert f"<code>{sv.get('name')}</code>" in doc, sv.get("name")
    for u in root.find("UnitDefinitions"):
        assert f"<code>{u.get('name')}</code>" in doc
    cats = {c.get("name") for c in root.find("LogCategories")}
    assert {"logStatusWarning", "logStatusDiscard", "logStatusError", "logStatusFatal", "logAll"} <= cats


def test_log_category_matches_the_status(fmu_dir):
    seen = probe(fmu_dir, "categories")
    labels = {1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal"}
    assert {s for s, _, _ in seen} == {2, 3}, seen
    for status, category, message in seen:
        assert category == f"logStatus{labels[status]}", (status, category, message)
    discards = [m for s, _, m in seen if s == 2]
    assert any("invalid parameters at initialisation: parameter EI" in m for m in discards)


def test_checksums_verify_with_sha256sum_and_build_hash_is_separate(fmu_dir):
    if shutil.which("sha256sum") is None:
        pytest.skip("sha256sum not installed")
    files = [f"{n}.fmu.sha256" for n in NAMES]
    r = subprocess.run(["sha256sum", "-c", *files], cwd=fmu_dir, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count(": OK") == 4
    for n in NAMES:
        with open(f"{fmu_dir}/{n}.fmu.build-hash") as f:
            assert re.fullmatch(r"[0-9a-f]{64}\n", f.read())


def test_build_prints_a_line_per_fmu_with_the_reason(tmp_path, capsys):
    out = str(tmp_path / "f")
    assert main(["build", "--out", out]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split(":")[0] for ln in lines] == [os.path.join(out, f"{n}.fmu") for n in NAMES]
    assert all(ln.endswith(": built (not built yet)") for ln in lines), lines
    with open(os.path.join(out, "Object.fmu"), "ab") as f:     # tamper with one FMU
        f.write(b"\0")
    assert main(["build", "--out", out]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].endswith("Object.fmu: built (Object.fmu does not match Object.fmu.sha256 (modified after it "
                             "was built))"), lines
    assert all("reused (same build inputs, checksum verified)" in ln for i, ln in enumerate(lines) if i != 2)
    again = build_fmus(PlantParameters(k1=2.0), 4, out, names=["Object"], log=lines.append)
    assert again["Object"][1] and "build inputs changed" in lines[-1]


def test_finalize_refuses_unknown_units_and_disagreeing_descriptions(fmu_dir):
    from fmus.packaging.metadata import MetadataError, finalize_model_description, unit_kind

    with zipfile.ZipFile(f"{fmu_dir}/Object.fmu") as z:
        text = z.read("modelDescription.xml").decode()
    info = {"parameters": PlantParameters().to_dict(), "fingerprint": PlantParameters().fingerprint()}
    assert finalize_model_description(text, "Object", info).count("<BaseUnit") == len(
        model_description(fmu_dir, "Object").find("UnitDefinitions"))
    bad_unit = text.replace('unit="N.s/m"', 'unit="furlong"', 1)
    with pytest.raises(MetadataError, match="r1: unit 'furlong' has no SI definition"):
        finalize_model_description(bad_unit, "Object", info)
    bad_desc = text.replace("[N]; power into the object", "[kN]; power into the object", 1)
    with pytest.raises(MetadataError, match=r"F: unit 'N' but the description states 'kN'"):
        finalize_model_description(bad_desc, "Object", info)
    with pytest.raises(MetadataError, match="modelIdentifier 'TimoshenkoObject' is not 'TimoshenkoBeam'"):
        finalize_model_description(text, "Beam", info)
    assert unit_kind("TimoshenkoBeamClamped") == "BeamClamped" and unit_kind("Beam") == "Beam"


def test_an_fmu_from_an_older_build_is_rebuilt_not_trusted(tmp_path):
    from fmus.packaging.build import build_inputs_digest, reuse_problem

    out = tmp_path / "old"
    build_fmus(PlantParameters(), 4, str(out), names=["Object"])
    digest = build_inputs_digest("Object", PlantParameters(), {"order": 4})
    assert reuse_problem(out / "Object.fmu", digest) is None
    (out / "Object.fmu.build-hash").unlink()
    (out / "Object.fmu.sha256").write_text(digest)          # the old layout: a bare build-input hash
    assert "no Object.fmu.build-hash" in reuse_problem(out / "Object.fmu", digest)
    lines = []
    assert build_fmus(PlantParameters(), 4, str(out), names=["Object"], log=lines.append)["Object"][1]
    assert "built (no Object.fmu.build-hash" in lines[0]
    r = subprocess.run(["sha256sum", "-c", "Object.fmu.sha256"], cwd=out, capture_output=True, text=True)
    assert r.returncode == 0 or shutil.which("sha256sum") is None


def test_inclusive_bounds_are_declared_where_fmi_can_express_them(fmu_dir):
    mins = {}
    for name in ("Beam", "Object"):
        for sv in model_description(fmu_dir, name).iter("ScalarVariable"):
            if sv[0].get("min") is not None:
                mins[sv.get("name")] = float(sv[0].get("min"))
    # the physical parameters state their ranges in words (and the master checks them with their meaning)
    assert mins == {"N": 1, "act_1_a": 0, "act_2_a": 0, "act_3_a": 0}
