"""The native (compiled C) FMUs against the pythonfmu reference: outputs, energy, model description,
importers (fmpy, fmutool, libcosim, SSP), FMU state, independent instances, scenarios with backend = "native"."""
import csv
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from orchestrator.engine.fmu import FmuCallError, FmuUnit
from orchestrator.engine.master import run_system
from orchestrator.interop.ssp import export_ssp, to_clamped
from orchestrator.spec.toml import ScenarioError
from orchestrator.spec.scenario import load_scenario, parse_scenario

from .helpers import open_unit, run_random

NAMES = ["Beam", "BeamClamped", "Object", "Controller"]
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENARIO = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")
STEP_SIZES = (0.01, 0.005, 0.02, 0.0137, 0.001)


def _random_run(fmu_dir, name, tag, steps=10_000, seed=7):
    u = open_unit(fmu_dir, name, instance=f"{name.lower()}_{tag}")
    try:
        outs = u.names("output")
        rec, U, H = run_random(u, steps, np.random.default_rng(seed), step_sizes=STEP_SIZES, record=outs)
    finally:
        u.close()
    return rec


@pytest.fixture(scope="module")
def pairs(native_dir, reference_dir):
    """name -> (pythonfmu outputs, native outputs) over 10^4 random held steps of varying size."""
    return {n: (_random_run(reference_dir, n, "py"), _random_run(native_dir, n, "native")) for n in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_native_outputs_equal_pythonfmu(pairs, name):
    ref, nat = pairs[name]
    assert sorted(ref) == sorted(nat)
    for var in ref:
        scale = max(1.0, float(np.abs(ref[var]).max()))
        err = float(np.abs(ref[var] - nat[var]).max()) / scale
        assert err <= 1e-12, f"{name}.{var}: relative difference {err:.2e}"
    assert np.abs(nat["H"]).max() > 0.1  # the random inputs really moved the unit


@pytest.mark.parametrize("name", NAMES)
def test_native_energy_balance_from_outputs(pairs, name):
    _, nat = pairs[name]
    H, E_in, E_diss = nat["H"], nat["E_in"], nat["E_diss"]
    residual = (H - H[0]) - (E_in - E_diss)
    scale = max(np.abs(H).max(), np.abs(E_in).max(), np.abs(E_diss).max())
    assert np.abs(residual).max() <= 1e-12 * scale
    assert np.all(np.diff(E_diss) >= 0)


def _native_against_pythonfmu(folder, name, tag, seed):
    """Random steps of the native unit ``name`` in ``folder`` and of its pythonfmu twin in ``folder/.pythonfmu``:
    every output equal to 1e-12 (relative to max(1, its size)) and the native energy balance closed; the native
    outputs."""
    runs = {}
    for kind, d in (("py", os.path.join(folder, ".pythonfmu")), ("native", folder)):
        u = open_unit(d, name, instance=f"{tag}_{kind}")
        try:
            runs[kind] = run_random(u, 2000, np.random.default_rng(seed), step_sizes=STEP_SIZES,
                                    record=u.names("output"))[0]
        finally:
            u.close()
    ref, nat = runs["py"], runs["native"]
    for var in ref:
        err = float(np.abs(ref[var] - nat[var]).max()) / max(1.0, float(np.abs(ref[var]).max()))
        assert err <= 1e-12, f"{tag}: {name}.{var}: relative difference {err:.2e}"
    H, E_in, E_diss = nat["H"], nat["E_in"], nat["E_diss"]
    scale = max(np.abs(H).max(), np.abs(E_in).max(), np.abs(E_diss).max())
    assert scale > 0 and np.abs((H - H[0]) - (E_in - E_diss)).max() <= 1e-12 * scale
    return nat


def test_native_static_controller_equals_pythonfmu(static_controller_dir):
    """The static feedback's lag (J = 0, R and Q diagonal): a diagonal step matrix, which the band sweeps
    (compiled for half-widths 1..4) once read outside of (a segmentation fault in fmi2DoStep)."""
    _native_against_pythonfmu(static_controller_dir, "Controller", "static", 12)


def test_native_beam_without_refinement_equals_pythonfmu(beam100_dir):
    """N = 100 (400 unknowns): the runtime's fused path without refinement (the Python stepper refines only
    dense systems) and the twisted band factorisation over long recurrences, against the pythonfmu Beam."""
    nat = _native_against_pythonfmu(beam100_dir, "Beam", "beam100", 11)
    assert np.abs(nat["H"]).max() > 0.1


@pytest.mark.parametrize("name", NAMES)
def test_native_fmpy_validate_and_fmutool_check(native_dir, name):
    path = f"{native_dir}/{name}.fmu"
    assert validate_fmu(path) == []
    code = ("import sys; from fmu_manipulation_toolbox.cli.fmutool import fmutool; "
            f"sys.argv = ['fmutool', '-input', {path!r}, '-check']; fmutool()")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    text = r.stdout + r.stderr
    assert r.returncode == 0, text
    assert "compliant with FMI-2.0" in text and "No semantic error" in text, text


def _md(path):
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml")), set(z.namelist())


@pytest.mark.parametrize("name", NAMES)
def test_native_model_description_is_the_pythonfmu_one(native_dir, reference_dir, name):
    nat, files = _md(f"{native_dir}/{name}.fmu")
    ref, _ = _md(f"{reference_dir}/{name}.fmu")
    from fmus.packaging.metadata import MODEL_IDENTIFIERS

    assert nat.get("modelName") == ref.get("modelName") == MODEL_IDENTIFIERS[name]
    assert nat.get("guid") != ref.get("guid")

    from fmus.native.generate import _is_const_parameter
    from fmus.packaging.metadata import read_model_structure

    def variables(root):
        return [(sv.get("name"), sv.get("valueReference"), child.tag, child.attrib)
                for sv in root.find("ModelVariables") for child in sv]

    assert variables(nat) == variables(ref)  # names, value references, types, units, starts
    constants = set()
    for a, b in zip(nat.find("ModelVariables"), ref.find("ModelVariables")):
        if b.get("causality") == "parameter" and _is_const_parameter(b.get("name")):
            # the plant parameters of the build: settable in the Python unit, constants of the C runtime
            assert (a.get("causality"), a.get("variability")) == ("local", "constant"), a.attrib
            constants.add(a.get("name"))
        else:
            assert a.attrib == b.attrib
    assert constants >= {"EI", "m_o"} & {sv.get("name") for sv in ref.find("ModelVariables")}
    for got, want in zip(read_model_structure(ET.tostring(nat)), read_model_structure(ET.tostring(ref))):
        assert got == {o: [d for d in deps if d not in constants] for o, deps in want.items()}
    for tag in ("UnitDefinitions", "DefaultExperiment"):
        a, b = nat.find(tag), ref.find(tag)
        assert (a is None) == (b is None), tag
        if a is not None:
            assert ET.tostring(a).split() == ET.tostring(b).split(), tag
    assert [c.get("name") for c in nat.find("LogCategories")] == [c.get("name") for c in ref.find("LogCategories")]
    assert "pythonfmu" not in ET.tostring(nat.find("LogCategories")).decode()
    cs = nat.find("CoSimulation")
    assert cs.get("modelIdentifier") == ref.find("CoSimulation").get("modelIdentifier")
    assert cs.get("needsExecutionTool") == "false"
    assert cs.get("canGetAndSetFMUstate") == "true" and cs.get("canSerializeFMUstate") == "true"
    sources = [f.get("name") for f in cs.find("SourceFiles")]
    assert sources == ["ph_unit.c", "unit_data.c"]
    assert {f"sources/{s}" for s in sources} <= files
    assert f"binaries/linux64/{cs.get('modelIdentifier')}.so" in files
    assert "documentation/index.html" in files


@pytest.mark.parametrize("name", NAMES)
def test_native_fmu_size(native_dir, name):
    assert os.path.getsize(f"{native_dir}/{name}.fmu") < 100_000


@pytest.mark.parametrize("name", ["Beam", "Controller"])
def test_native_rollback_and_serialisation_bit_exact(native_dir, name):
    u = open_unit(native_dir, name, instance=f"{name}_rb")
    v = open_unit(native_dir, name, instance=f"{name}_fresh")
    try:
        ins, outs = [u.ref(n) for n in u.names("input")], [u.ref(n) for n in u.names("output")]
        rng = np.random.default_rng(3)
        t = 0.0
        for _ in range(50):
            u.set_real(ins, list(rng.standard_normal(len(ins))))
            u.do_step(t, 0.01)
            t += 0.01
        s = u.get_state()
        data = u.serialize_state(s)
        x = list(rng.standard_normal(len(ins)))
        u.set_real(ins, x)
        u.do_step(t, 0.013)
        first = u.get_real(outs)
        u.set_state(s, t)
        u.set_real(ins, x)
        u.do_step(t, 0.013)
        assert u.get_real(outs) == first  # bit for bit
        s2 = v.deserialize_state(data)
        v.set_state(s2, t)
        v.set_real(ins, x)
        v.do_step(t, 0.013)
        assert v.get_real(outs) == first
        u.free_state(s)
        v.free_state(s2)
    finally:
        u.close()
        v.close()


def test_native_state_of_another_unit_or_build_refused(native_dir):
    b = open_unit(native_dir, "Beam", instance="beam_state")
    o = open_unit(native_dir, "Object", instance="object_state")
    c = open_unit(native_dir, "BeamClamped", instance="clamped_state")
    try:
        so = o.get_state()
        with pytest.raises(FmuCallError) as exc:
            b.set_state(so, 0.0)
        assert exc.value.status == "error" and "belongs to unit kind 'Object'" in str(exc.value)
        data = bytearray(o.serialize_state(so))
        with pytest.raises(FmuCallError, match="expected"):
            b.deserialize_state(bytes(data))
        sb = b.get_state()
        data = bytearray(b.serialize_state(sb))
        data[20] ^= 0x11  # inside the GUID of the build
        with pytest.raises(FmuCallError, match="another build"):
            b.deserialize_state(bytes(data))
        with pytest.raises(FmuCallError):   # same size class? BeamClamped has another kind and size
            c.deserialize_state(bytes(b.serialize_state(sb)))
        o.free_state(so)
        b.free_state(sb)
    finally:
        for u in (b, o, c):
            u.close()


def test_two_native_instances_are_independent(native_dir):
    alone = _random_run(native_dir, "Beam", "alone", steps=300, seed=11)
    u = open_unit(native_dir, "Beam", instance="beam_a")
    w = open_unit(native_dir, "Beam", instance="beam_b")
    try:
        ins, outs = u.names("input"), u.names("output")
        rng_u, rng_w = np.random.default_rng(11), np.random.default_rng(99)
        Uu = rng_u.standard_normal((300, len(ins)))
        Hu = rng_u.choice(np.asarray(STEP_SIZES), size=300)
        tu = tw = 0.0
        got = []
        for k in range(300):
            u.set_real([u.ref(n) for n in ins], list(Uu[k]))
            w.set_real([w.ref(n) for n in ins], list(rng_w.standard_normal(len(ins))))
            u.do_step(tu, Hu[k])
            w.do_step(tw, 0.003)
            tu += Hu[k]
            tw += 0.003
            got.append(u.get_real([u.ref(n) for n in outs]))
        got = np.array(got)
        for i, n in enumerate(outs):
            assert np.array_equal(got[:, i], alone[n][1:]), n
    finally:
        u.close()
        w.close()


def test_libcosim_runs_native_units_like_fmpy(native_dir):
    from orchestrator.interop.libcosim import LibcosimUnit

    lc = LibcosimUnit(f"{native_dir}/Object.fmu", 0.01, "object")
    fu = open_unit(native_dir, "Object", instance="object_fmpy")
    try:
        t = 0.0
        for k in range(200):
            F, T = np.sin(0.1 * k), np.cos(0.07 * k)
            lc.set(["F", "T"], [F, T])
            lc.step(1)
            fu.set_real([fu.ref("F"), fu.ref("T")], [F, T])
            fu.do_step(t, 0.01)
            t += 0.01
        names = ["v", "w", "q_1", "q_2", "H", "E_in", "E_diss"]
        # libcosim counts time in nanoseconds, so its h may differ from 0.01 in the last bit
        np.testing.assert_allclose(lc.get(names), fu.get_real([fu.ref(n) for n in names]), rtol=1e-13, atol=1e-15)
    finally:
        fu.close()


def _native_spec(tmp_path, stop_time):
    text = open(SCENARIO).read().replace("[build]", '[build]\nbackend = "native"', 1)
    text = text.replace("stop_time = 100.0", f"stop_time = {stop_time}")
    path = tmp_path / "closed_loop_native.toml"
    path.write_text(text)
    return load_scenario(str(path))


def _q2(spec, out, fmu_dir, algorithm, stop_time):
    paths = {n: os.path.join(fmu_dir, u.fmu) for n, u in spec.units.items()}
    run_system(spec, str(out), algorithm=algorithm, stop_time=stop_time, progress=False, paths=paths)
    with open(os.path.join(out, "results.csv")) as f:
        return np.array([float(r["object.q_2"]) for r in csv.DictReader(f)])


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel", "implicit"])
def test_closed_loop_q2_native_equals_pythonfmu(tmp_path, native_dir, reference_dir, algorithm):
    spec = _native_spec(tmp_path, 3.0)
    assert spec.build["backend"] == "native"
    ref = _q2(spec, tmp_path / "ref", reference_dir, algorithm, 3.0)
    nat = _q2(spec, tmp_path / "nat", native_dir, algorithm, 3.0)
    assert len(ref) == len(nat) == 301
    assert np.abs(ref - nat).max() <= 1e-10 * np.abs(ref).max()


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel", "implicit"])
def test_closed_loop_q2_native_equals_pythonfmu_full_horizon(tmp_path, native_dir, reference_dir, algorithm):
    spec = _native_spec(tmp_path, 100.0)
    ref = _q2(spec, tmp_path / "ref", reference_dir, algorithm, 100.0)
    nat = _q2(spec, tmp_path / "nat", native_dir, algorithm, 100.0)
    assert np.abs(ref - nat).max() <= 1e-10 * np.abs(ref).max()


def test_libcosim_runs_the_exported_ssp_of_native_units(tmp_path, native_dir):
    from orchestrator.interop.libcosim import ssp_samples

    spec = to_clamped(load_scenario(SCENARIO))
    paths = {n: os.path.join(native_dir, u.fmu) for n, u in spec.units.items()}
    ssp = export_ssp(spec, paths, str(tmp_path / "closed_loop_native.ssp"))
    h, T = 0.01, 3.0
    ours = _q2(spec, tmp_path / "ours", native_dir, "jacobi", T)[1:]
    _, theirs, _ = ssp_samples(ssp, "object", "q_2", h, T)
    assert len(theirs) == len(ours)
    assert np.abs(ours - theirs).max() <= 1e-8 * np.abs(ours).max()


def test_scenario_backend_is_validated(tmp_path):
    text = open(SCENARIO).read().replace("[build]", '[build]\nbackend = "cython"', 1)
    with pytest.raises(ScenarioError, match="build.backend.*must be one of pythonfmu, native"):
        parse_scenario(str(tmp_path / "x.toml"), text)


def test_cli_build_backend_native(tmp_path):
    out = tmp_path / "fmus"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "build", "--backend", "native", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    for name in NAMES:
        assert f"{out / name}.fmu: built (compiled C" in r.stdout
        assert _md(str(out / f"{name}.fmu"))[0].find("CoSimulation").get("needsExecutionTool") == "false"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "build", "--backend", "native", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and sum(f"{out / n}.fmu: reused (native" in r.stdout for n in NAMES) == 4, r.stdout
    u = FmuUnit(str(out / "Object.fmu"), "object_cli")
    u.initialize(0.0, {"q_1_0": 0.25})
    assert u.get_real([u.ref("q_1")]) == [0.25]
    u.close()


def test_scenario_with_native_backend_builds_and_runs_native_units(tmp_path):
    from orchestrator.engine.units import resolve_fmus

    spec = _native_spec(tmp_path, 0.5)
    paths = resolve_fmus(spec, str(tmp_path / "fmus"))
    for path in paths.values():
        assert _md(path)[0].find("CoSimulation").get("needsExecutionTool") == "false", path
    res = run_system(spec, str(tmp_path / "run"), progress=False, paths=paths)
    assert res.steps == 50 and res.energy["complete"]
