"""The build command: only what changed is rebuilt; parameters and fingerprints are recorded; errors are clear."""
import json
import zipfile

import pytest

from fmus.controller.model import ControllerFileError, controller_from_dict
from fmus.parameters import PlantParameters
from fmus.packaging.build import BuildError, build_fmus
from orchestrator.cli import main


def test_rebuilds_only_what_changed(tmp_path):
    out = str(tmp_path / "f")
    first = build_fmus(PlantParameters(), 4, out, names=["Object", "Controller"])
    assert all(rebuilt for _, rebuilt in first.values())
    again = build_fmus(PlantParameters(), 4, out, names=["Object", "Controller"])
    assert not any(rebuilt for _, rebuilt in again.values())
    other_order = build_fmus(PlantParameters(), 3, out, names=["Object", "Controller"])
    assert other_order["Controller"][1] and not other_order["Object"][1]
    changed = build_fmus(PlantParameters(k1=2.0), 3, out, names=["Object"])
    assert changed["Object"][1]
    with zipfile.ZipFile(changed["Object"][0]) as z:
        info = json.loads(z.read("resources/build_info.json"))
    assert info["parameters"]["k1"] == 2.0 and info["fingerprint"] == PlantParameters(k1=2.0).fingerprint()
    with zipfile.ZipFile(other_order["Controller"][0]) as z:
        names = z.namelist()
        info = json.loads(z.read("resources/build_info.json"))
    assert "resources/fmus/ph.py" in names and "resources/fmus/controller/design.py" in names   # shared code bundled
    assert len(info["controller"]["Jc"]) == 3 and info["controller"]["plant_fingerprint"] == PlantParameters().fingerprint()


def test_non_passive_design_is_refused(tmp_path):
    with pytest.raises(BuildError, match="failed its checks: the order-7 controller is not certified passive .*"
                                         "--passivity enforce.*--allow-failed-checks"):
        build_fmus(PlantParameters(), 7, str(tmp_path / "g"), names=["Controller"], passivity="check")
    assert not (tmp_path / "g" / "Controller.fmu").exists()


def test_allowed_non_passive_comparison_controller(tmp_path):
    """passivity='check' + allow_failed_checks: the unprojected controller, marked non-passive, with a warning."""
    with pytest.warns(UserWarning, match="failed its checks"):
        res = build_fmus(PlantParameters(), 4, str(tmp_path / "n"), names=["Controller"], passivity="check",
                         allow_failed_checks=True)
    with zipfile.ZipFile(res["Controller"][0]) as z:
        info = json.loads(z.read("resources/build_info.json"))
    ctrl = info["controller"]
    assert ctrl["passive"] is False and ctrl["design"]["checks"]["passive"] is False
    sys_, _ = controller_from_dict(ctrl)
    import numpy as np
    assert np.linalg.eigvalsh(sys_.R)[0] < 0           # the indefinite Rc is kept, not projected
    # the default (enforced) controller of the same order is another build input
    again = build_fmus(PlantParameters(), 4, str(tmp_path / "n"), names=["Controller"])
    assert again["Controller"][1]


def test_design_keywords_enter_the_hash(tmp_path):
    out = str(tmp_path / "k")
    build_fmus(PlantParameters(), 4, out, names=["Controller"])
    for kw in ({"theta_weight": 50.0}, {"energy_weight": 1e-8}, {"state_weight": 1e-6}, {"input_weight": 0.2},
               {"reduction": "phirka"}):
        assert build_fmus(PlantParameters(), 4, out, names=["Controller"], **kw)["Controller"][1], kw
    assert not build_fmus(PlantParameters(), 4, out, names=["Controller"], reduction="phirka")["Controller"][1]


def test_cli_build_reports_errors(tmp_path, capsys):
    assert main(["build", "--order", "7", "--passivity", "check", "--out", str(tmp_path / "h")]) != 0
    err = capsys.readouterr().err
    assert "not certified passive" in err and len(err.strip().splitlines()) == 1
    assert main(["build", "--order", "0", "--out", str(tmp_path / "h")]) != 0


def test_controller_description_validation():
    good = {"Jc": [[0.0]], "Rc": [[1.0]], "Qc": [[1.0]], "Bc": [[1.0]],
            "plant_parameters": PlantParameters().to_dict(), "plant_fingerprint": PlantParameters().fingerprint()}
    sys_, params = controller_from_dict(good)
    assert sys_.nstates == 1 and params == PlantParameters()
    bad = dict(good, plant_fingerprint="deadbeef", Rc=[[-1.0]])
    with pytest.raises(ControllerFileError, match="plant_fingerprint deadbeef does not match"):
        controller_from_dict(bad)
    with pytest.raises(ControllerFileError, match="missing key 'Jc'.*missing key 'Bc'"):
        controller_from_dict({"Rc": [[1.0]], "Qc": [[1.0]], "plant_parameters": {}, "plant_fingerprint": ""})
    with pytest.raises(ControllerFileError, match="R is not positive semidefinite"):
        controller_from_dict(dict(good, Rc=[[-1.0]]))


def test_the_python_runtime_is_compiled_once_per_process(tmp_path, monkeypatch):
    """The pythonfmu units' C runtime: the second build in a process writes the bytes of the first compilation."""
    from fmus.packaging import build as b

    monkeypatch.setattr(b, "_RUNTIME_BYTES", {})
    first = b.compile_python_runtime(tmp_path / "a.so").read_bytes()

    def no_compiler(*args):
        raise AssertionError("compiled again")

    monkeypatch.setattr(b, "_compile_python_runtime", no_compiler)
    assert b.compile_python_runtime(tmp_path / "b.so").read_bytes() == first
