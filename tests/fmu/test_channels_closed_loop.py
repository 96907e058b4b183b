"""The closed loop with delayed actuator bonds (issue 21), native units.

Wave bonds with a 10 ms delay: the total balance (with the line's stored energy) closes and theta_b settles;
direct bonds with the same delay on the N = 40 true plant (controller designed on N = 10): unstable by the
eigenvalues of the co-simulated loop (orchestrator.engine.loop_prediction), and the energy watchdog stops the run.
"""
import json
import os
import zipfile

import numpy as np
import pytest

from fmus.controller.model import controller_from_dict
from fmus.metrics import response_metrics
from fmus.parameters import PlantParameters
from fmus.plant import assemble_plant
from orchestrator.store.csv import read_csv
from orchestrator.engine.loop_prediction import loop_response, sampled_growth_rate
from orchestrator.engine.master import RunFailed, run_system
from orchestrator.spec.settings import WatchdogSettings
from orchestrator.spec.scenario import load_scenario

from .conftest import _build_native

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENARIO = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")
#: wave impedance of each actuator bond, 1 / |controller gain| of its channel near the loop's frequency
IMPEDANCE = (8.4, 0.028, 0.015)


@pytest.fixture(scope="module")
def beam40(tmp_path_factory):
    return _build_native(tmp_path_factory, "native40", PlantParameters(N=40), names=["Beam"])


def _controller(native_dir):
    with zipfile.ZipFile(os.path.join(native_dir, "Controller.fmu")) as z:
        return controller_from_dict(json.loads(z.read("resources/build_info.json"))["controller"])[0]


def _spec(kind, delay, stop, N=10):
    spec = load_scenario(SCENARIO)
    for b in spec.bonds:
        if b.name.startswith("actuator"):
            b.delay, b.kind = delay, kind
            b.impedance = IMPEDANCE[int(b.name[-1]) - 1] if kind == "wave" else None
    spec.stop_time = stop
    if N != 10:   # the true plant on another mesh, the controller designed on N = 10
        spec.build = dict(spec.build, elements=N, design_parameters={}, design_elements=10)
    return spec


def _paths(native_dir, beam_dir=None):
    return {"beam": os.path.join(beam_dir or native_dir, "Beam.fmu"),
            "object": os.path.join(native_dir, "Object.fmu"),
            "controller": os.path.join(native_dir, "Controller.fmu")}


def test_wave_bonds_10ms_balance_closes_and_theta_settles(native_dir, tmp_path):
    plant = assemble_plant(PlantParameters()).restricted
    ctrl = _controller(native_dir)
    assert sampled_growth_rate(plant, ctrl, 0.01, 1, "wave", IMPEDANCE) < 0          # predicted stable
    assert sampled_growth_rate(plant, ctrl, 0.01, 1, "direct") > 0                     # the direct bond is not
    wave = run_system(_spec("wave", 0.01, 60.0), str(tmp_path / "wave"), paths=_paths(native_dir), progress=False)
    e = wave.energy
    assert abs(e["total_residual"]) <= 1e-12 * e["energy_scale"]
    assert e["max_abs_total_residual"] <= 1e-12 * e["energy_scale"]
    assert all(abs(ch["energy_created"]) <= 1e-12 * e["energy_scale"] for ch in e["channels"].values())
    assert e["line_energy"] > 0 and set(e["channels"]) == {"actuator_1", "actuator_2", "actuator_3"}
    d = read_csv(os.path.join(wave.out, "results.csv"))
    r = response_metrics(np.asarray(d["time"]), np.asarray(d["object.q_2"]))
    ref = run_system(_spec("direct", 0.0, 60.0), str(tmp_path / "ref"), paths=_paths(native_dir), progress=False)
    d0 = read_csv(os.path.join(ref.out, "results.csv"))
    r0 = response_metrics(np.asarray(d0["time"]), np.asarray(d0["object.q_2"]))
    assert r["settling_5"] < 10.0 and r["final"] == pytest.approx(r0["final"], rel=1e-3)


def test_direct_bonds_10ms_on_n40_unstable_and_stopped(native_dir, beam40, tmp_path):
    plant = assemble_plant(PlantParameters(N=40)).restricted
    growth = sampled_growth_rate(plant, _controller(native_dir), 0.01, 1, "direct")
    assert growth > 0.02                                                              # predicted unstable
    spec = _spec("direct", 0.01, 300.0, N=40)
    with pytest.raises(RunFailed, match="energy watchdog") as info:
        run_system(spec, str(tmp_path / "direct"), paths=_paths(native_dir, beam40), progress=False,
                   watchdog=WatchdogSettings("stop"))
    with open(tmp_path / "direct" / "energy.json") as f:
        e = json.load(f)
    assert e["status"] == "failed" and e["watchdog"]["status"] == "stopped" and e["t"] < 300.0
    assert abs(e["total_residual"] - e["bond_residual_sum"]) <= 1e-9 * e["energy_scale"]
    # the same plant and delay with wave bonds: predicted stable
    assert sampled_growth_rate(plant, _controller(native_dir), 0.01, 1, "wave", IMPEDANCE) < 0
    assert "actuator" in str(info.value)


@pytest.mark.parametrize("kind,gains", [("direct", None), ("wave", (0.6, 1.7, 1.2))])
def test_cosimulation_is_the_predicted_loop_map(native_dir, tmp_path, kind, gains):
    """The co-simulated closed loop (implicit, 20 ms bond delay = 2 steps, actuator gains) equals the recursion of
    the one-step map whose eigenvalues the sweep uses, to rounding."""
    spec = _spec(kind, 0.02, 10.0)
    if gains:
        spec.units["beam"].parameters.update({f"g_{i}": g for i, g in enumerate(gains, start=1)})
    res = run_system(spec, str(tmp_path / kind), paths=_paths(native_dir), progress=False,
                     watchdog=WatchdogSettings("off"))
    q = np.asarray(read_csv(os.path.join(res.out, "results.csv"))["object.q_2"])
    plant = assemble_plant(PlantParameters())
    rows = plant.output_rows("constrained", ("theta_b",)) @ plant.to_physical("eliminated")
    pred = loop_response(plant.level("eliminated"), _controller(native_dir), 0.01, 2, len(q) - 1, rows,
                         [1.0, 1.0, 1.0], kind, IMPEDANCE if kind == "wave" else None, gains)[:, 0]
    assert np.abs(q - pred).max() <= 1e-10 * np.abs(q).max()
    if gains:   # the beam books its gain error, and the total balance with the line still closes
        e = res.energy
        assert abs(e["units"]["beam"]["E_ext"]) > 1e-3 * e["energy_scale"]
        assert abs(e["units"]["beam"]["balance_residual"]) <= 1e-12 * e["energy_scale"]
        assert abs(e["total_residual"]) <= 1e-12 * e["energy_scale"]
