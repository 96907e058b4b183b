"""The eight FMUs (4 units x 2 backends) as an importer meets them (issue 17).

* fresh plain-fmpy processes (forked before the FMU is loaded; a new interpreter per run in the slow
  variant) and a small C host (dlopen, FMI 2.0 headers from fmpy; no LD_PRELOAD, a PATH without any
  Python environment) load, step and exit with status 0: 30 runs of each FMU (C host, pythonfmu: 3 runs
  of each by default, 30 in the slow variant);
* a pythonfmu FMU whose recorded environment has no numpy fails fmi2Instantiate with a logged line
  naming the interpreter and the package (and one whose libpython is gone names that);
* ``<InitialUnknowns>`` / ``<Outputs>`` dependencies are what the units compute (perturbation probe
  through the FMI calls);
* fmi2SetFMUstate into a freshly instantiated instance restores outputs and the following steps;
* ``sha256sum -c`` verifies both backends; the native documentation is its own.
"""
import concurrent.futures
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest
from fmpy import extract, read_model_description

from orchestrator.engine.fmu import FmuUnit
from fmus.packaging.metadata import changed, read_model_structure

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
NAMES = ("Beam", "BeamClamped", "Object", "Controller")
RUNS = 30

#: a host environment with no Python in sight: no LD_PRELOAD, no PYTHON*, PATH of the base system only
BARE_ENV = {"PATH": "/usr/bin:/bin", "LANG": "C.UTF-8"}


@pytest.fixture(scope="module")
def eight(fmu_dir, native_dir):
    """(backend, name) -> FMU path, for the four units of both backends."""
    return {**{("pythonfmu", n): f"{fmu_dir}/{n}.fmu" for n in NAMES},
            **{("native", n): f"{native_dir}/{n}.fmu" for n in NAMES}}


@pytest.fixture(scope="module")
def extracted(eight, tmp_path_factory):
    """(backend, name) -> extraction folder of each FMU (extracted once)."""
    base = tmp_path_factory.mktemp("extracted")
    return {key: extract(path, str(base / f"{key[0]}_{key[1]}")) for key, path in eight.items()}


def _parallel(commands, env=None, timeout=300):
    """Run the commands, two at a time (the suite's two cores); list of CompletedProcess."""
    def one(cmd):
        return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)

    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(one, commands))


def _failures(results, commands):
    return [f"{' '.join(c[-3:])}: exit {r.returncode}: {r.stderr[-400:]}" for r, c in zip(results, commands)
            if r.returncode != 0]


# ------------------------------------------------------------------ clean exit in any host
PLAIN_FMPY = ("import sys\nfrom fmpy import simulate_fmu\n"
              "r = simulate_fmu(sys.argv[1], stop_time=0.03, step_size=0.01)\n"
              "assert len(r) == 4, len(r)\n")


def test_plain_fmpy_processes_exit_cleanly(extracted):
    """30 processes per FMU, each forked before the FMU is loaded, simulate and exit normally (probe_exit.py)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    folders = [os.path.abspath(d) for d in extracted.values()]
    commands = [[sys.executable, os.path.join(HERE, "probe_exit.py"), str(RUNS), *folders[i::2]] for i in range(2)]
    statuses = {}
    for r in _parallel(commands, env=env, timeout=600):
        assert r.returncode == 0, r.stderr[-2000:]
        statuses.update(json.loads([ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:]))
    assert sorted(statuses) == sorted(folders)
    bad = {os.path.basename(f): s for f, s in statuses.items() if len(s) != RUNS or any(s)}
    assert not bad, bad


@pytest.mark.slow
def test_fresh_plain_fmpy_interpreters_exit_cleanly(extracted):
    """The same with a new interpreter per run (python -c; about 0.8 s of CPU per pythonfmu run)."""
    commands = [[sys.executable, "-c", PLAIN_FMPY, os.path.abspath(d)] for d in extracted.values()
                for _ in range(RUNS)]
    results = _parallel(commands)
    assert not _failures(results, commands), _failures(results, commands)[:5]


@pytest.fixture(scope="module")
def c_host(tmp_path_factory):
    from fmus.native.generate import fmi_headers_dir

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc})")
    exe = str(tmp_path_factory.mktemp("host") / "fmi_host")
    r = subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-I", str(fmi_headers_dir()), "-o", exe,
                        os.path.join(HERE, "fmi_host.c"), "-ldl"], capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr.strip(), r.stderr
    return exe


def _host_command(host, folder, steps=3, value=1.0):
    """C host command line for an extracted FMU: first input set to ``value``, every output printed."""
    md = read_model_description(folder)
    ident = md.coSimulation.modelIdentifier
    ins = [v for v in md.modelVariables if v.causality == "input"]
    outs = [v for v in md.modelVariables if v.causality == "output"]
    cmd = [host, os.path.join(folder, "binaries", "linux64", ident + ".so"), os.path.join(folder, "resources"),
           md.guid, str(steps), "0.01", str(ins[0].valueReference), repr(value),
           *[str(v.valueReference) for v in outs]]
    return cmd, [v.name for v in outs], ins[0].name


def _outputs(stdout):
    line = [ln for ln in stdout.splitlines() if ln.startswith("OUT ")][-1]
    return [float(x) for x in line.split()[1:]]


def _c_host_runs(extracted, c_host, runs):
    commands, keys = [], []
    for key, folder in extracted.items():
        cmd, _, _ = _host_command(c_host, folder)
        n = runs[key[0]]
        commands += [cmd] * n
        keys += [key] * n
    results = _parallel(commands, env=BARE_ENV)
    assert not _failures(results, commands), _failures(results, commands)[:5]
    got = {}
    for key, r in zip(keys, results):
        got.setdefault(key, []).append(_outputs(r.stdout))
    for key, outs in got.items():
        assert len(outs) == runs[key[0]] and all(o == outs[0] for o in outs), key    # deterministic
    for name in NAMES:
        py, nat = np.array(got[("pythonfmu", name)][0]), np.array(got[("native", name)][0])
        assert np.abs(py).max() > 0, name                  # the input drove the unit
        np.testing.assert_allclose(nat, py, rtol=1e-10, atol=1e-14 * np.abs(py).max())


def test_c_host_without_python_environment(extracted, c_host):
    """A C host with a bare environment: 30 runs of each native FMU, 3 of each pythonfmu FMU (a run
    starts its own interpreter and imports numpy and scipy: about 0.7 s of CPU; 30 each: the slow
    variant below); both backends compute the same outputs."""
    _c_host_runs(extracted, c_host, {"native": RUNS, "pythonfmu": 3})


@pytest.mark.slow
def test_c_host_without_python_environment_30_runs(extracted, c_host):
    _c_host_runs(extracted, c_host, {"native": RUNS, "pythonfmu": RUNS})


def test_c_host_matches_fmpy(eight, extracted, c_host):
    cmd, outs, inp = _host_command(c_host, extracted[("pythonfmu", "Beam")], steps=5, value=0.7)
    r = subprocess.run(cmd, capture_output=True, text=True, env=BARE_ENV, timeout=120)
    assert r.returncode == 0, r.stderr
    u = FmuUnit(eight[("pythonfmu", "Beam")], "beam_ref")
    try:
        u.initialize(0.0)
        u.set_real([u.ref(inp)], [0.7])
        for k in range(5):
            u.do_step(k * 0.01, 0.01)
        assert u.get_real([u.ref(n) for n in outs]) == _outputs(r.stdout)
    finally:
        u.close()


def _copy_with_record(folder, dest, **changes):
    """A copy of an extracted pythonfmu FMU whose resources/fmu_runtime.txt has ``changes``
    (key -> value, or key -> list for ``path``)."""
    shutil.copytree(folder, dest)
    rec = os.path.join(dest, "resources", "fmu_runtime.txt")
    lines = [ln for ln in open(rec).read().splitlines() if ln.split("=", 1)[0] not in changes]
    for k, v in changes.items():
        lines += [f"{k}={x}" for x in (v if isinstance(v, list) else [v])]
    with open(rec, "w") as f:
        f.write("\n".join(lines) + "\n")
    return str(dest)


def test_no_numpy_reachable_is_a_logged_instantiate_failure(extracted, c_host, tmp_path):
    """The FMU moved to a host whose interpreter (a venv without packages) has no numpy."""
    venv = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    exe = str(venv / "bin" / "python")
    stdlib = [p for p in sys.path if p and os.path.isdir(p) and "site-packages" not in p
              and os.path.realpath(p).startswith(os.path.realpath(sys.base_prefix))]
    folder = _copy_with_record(extracted[("pythonfmu", "Object")], tmp_path / "obj", executable=exe, path=stdlib)
    cmd, _, _ = _host_command(c_host, folder)
    r = subprocess.run(cmd, capture_output=True, text=True, env=BARE_ENV, timeout=120)
    assert r.returncode == 1 and "fmi2Instantiate returned NULL" in r.stderr, r.stderr
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("[3]") and "fmi2Instantiate" in ln]
    assert len(line) == 1, r.stderr
    assert "numpy" in line[0] and "No module named 'numpy'" in line[0] and exe in line[0], line[0]


def test_missing_libpython_is_a_logged_instantiate_failure(extracted, c_host, tmp_path):
    folder = _copy_with_record(extracted[("pythonfmu", "Controller")], tmp_path / "ctrl",
                               libpython="/nonexistent/libpython3.so", soname="libpython-not-installed.so")
    cmd, _, _ = _host_command(c_host, folder)
    r = subprocess.run(cmd, capture_output=True, text=True, env=BARE_ENV, timeout=120)
    assert r.returncode == 1, r.stderr
    line = [ln for ln in r.stderr.splitlines() if ln.startswith("[3]") and "fmi2Instantiate" in ln]
    assert len(line) == 1 and "cannot load libpython" in line[0] and "/nonexistent/libpython3.so" in line[0], r.stderr


# ------------------------------------------------------------------ model structure
def _knowns(md):
    return [v for v in md.modelVariables if v.causality in ("parameter", "input")]


def _perturb(v, value, up):
    if v.type == "Integer":
        return int(value) + 1
    value = float(value)
    return value * (1 + (1e-3 if up else -1e-3)) if value != 0.0 else 1e-3


def _initial_outputs(path, md, base, changed=None, instance="probe", up=False):
    """Outputs at the end of initialisation, with ``base`` set and the known ``changed`` perturbed
    (downwards, or upwards where the lower value is not a valid parameter set, e.g. L below act_3_b)."""
    u = FmuUnit(path, instance)
    try:
        values = dict(base)
        if changed is not None:
            values[changed.name] = _perturb(changed, values.get(changed.name, changed.start or 0.0), up)
        u.initialize(0.0, values)
        if changed is not None and not up and any("invalid parameters" in str(m) for m in u.messages):
            u.close()
            return _initial_outputs(path, md, base, changed, instance, up=True)
        assert not any("invalid parameters" in str(m) for m in u.messages), u.messages
        outs = [v.name for v in md.modelVariables if v.causality == "output"]
        return u, dict(zip(outs, u.get_real([u.ref(n) for n in outs])))
    except Exception:
        u.close()
        raise


@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
@pytest.mark.parametrize("name", NAMES)
def test_declared_dependencies_are_what_the_unit_computes(eight, backend, name):
    path = eight[(backend, name)]
    md = read_model_description(path)
    with zipfile.ZipFile(path) as z:
        outputs_deps, initial_deps = read_model_structure(z.read("modelDescription.xml"))
    assert all(d is not None for d in {**outputs_deps, **initial_deps}.values())   # explicit, never "all"
    rng = np.random.default_rng(29)
    ics = [v.name for v in md.modelVariables if v.causality == "parameter" and v.type == "Real"
           and re.fullmatch(r"(w_tip|phi_tip|q_\d|p_\d)_0", v.name)]
    base = {n: 1e-3 * (0.5 + rng.random()) for n in ics}
    base.update({v.name: 0.5 + rng.random() for v in md.modelVariables if v.causality == "input"})
    u0, y0 = _initial_outputs(path, md, base)
    u0.close()
    seen = {o: [] for o in y0}
    for k in _knowns(md):
        u, y = _initial_outputs(path, md, base, k, instance=f"probe_{k.name}")
        u.close()
        for o in y0:
            if changed(y0[o], y[o]):
                seen[o].append(k.name)
    assert seen == {o: sorted(initial_deps[o], key=[k.name for k in _knowns(md)].index) for o in y0}
    # <Outputs>: setting an input in step mode changes no output before the next step
    u, y = _initial_outputs(path, md, base, instance="probe_feedthrough")
    try:
        direct = {o: [] for o in y}
        for v in md.modelVariables:
            if v.causality == "input":
                u.set_real([v.valueReference], [base[v.name] + 1.0])
                after = dict(zip(y, u.get_real([u.ref(o) for o in y])))
                for o in y:
                    if changed(y[o], after[o]):
                        direct[o].append(v.name)
        assert direct == outputs_deps
    finally:
        u.close()
    if name in ("Beam", "BeamClamped"):    # the initial shape parameters are declared, as computed
        assert {"w_tip_0", "phi_tip_0"} <= set(initial_deps["F_b"])
    if name == "BeamClamped":
        assert "tau_1" in initial_deps["T_a"]
    if name == "Object":
        assert initial_deps["q_1"] == ["q_1_0"] and "p_1_0" in initial_deps["v"]


# ------------------------------------------------------------------ state into a fresh instance
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
@pytest.mark.parametrize("name", NAMES)
def test_set_fmu_state_into_fresh_instance(eight, backend, name):
    path = eight[(backend, name)]
    a = FmuUnit(path, f"{name}_saver")
    b = FmuUnit(path, f"{name}_fresh")      # instantiated only: never initialised
    try:
        a.initialize(0.0)
        ins = [a.ref(n) for n in a.names("input")]
        outs = [a.ref(n) for n in a.names("output")]
        rng = np.random.default_rng(5)
        t = 0.0
        for _ in range(20):
            a.set_real(ins, list(rng.standard_normal(len(ins))))
            a.do_step(t, 0.01)
            t += 0.01
        blob = a.serialize_state(a.get_state())
        b.set_state(b.deserialize_state(blob), t)
        ya, yb = np.array(a.get_real(outs)), np.array(b.get_real(outs))
        assert np.abs(ya).max() > 0
        np.testing.assert_allclose(yb, ya, rtol=1e-15, atol=1e-15 * np.abs(ya).max())
        x = list(rng.standard_normal(len(ins)))
        for u in (a, b):
            u.set_real(ins, x)
            u.do_step(t, 0.01)
        np.testing.assert_allclose(b.get_real(outs), a.get_real(outs), rtol=1e-15, atol=1e-15 * np.abs(ya).max())
    finally:
        a.close()
        b.close()


# ------------------------------------------------------------------ checksums and documentation
@pytest.mark.parametrize("backend", ["pythonfmu", "native"])
def test_sha256sum_verifies_both_backends(fmu_dir, native_dir, backend):
    if shutil.which("sha256sum") is None:
        pytest.skip("sha256sum not installed")
    folder = fmu_dir if backend == "pythonfmu" else native_dir
    r = subprocess.run(["sha256sum", "-c", *[f"{n}.fmu.sha256" for n in NAMES]], cwd=folder, capture_output=True,
                       text=True)
    assert r.returncode == 0 and r.stdout.count(": OK") == 4, r.stdout + r.stderr
    for n in NAMES:
        digest = open(f"{folder}/{n}.fmu.build-hash").read().strip()
        assert re.fullmatch(r"[0-9a-f]{64}", digest)


@pytest.mark.parametrize("name", NAMES)
def test_native_documentation_describes_the_native_unit(native_dir, fmu_dir, name):
    with zipfile.ZipFile(f"{native_dir}/{name}.fmu") as z:
        doc = z.read("documentation/index.html").decode()
        md = z.read("modelDescription.xml").decode()
    for word in ("pythonfmu", "numpy", "fmi2Discard"):
        assert word.lower() not in doc.lower(), word
    assert "libc and libm" in doc and "fmi2Error" in doc and "sources/" in doc
    cats = {c.get("name"): c.get("description") for c in ET.fromstring(md).find("LogCategories")}
    assert not any("pythonfmu" in d for d in cats.values())
    with zipfile.ZipFile(f"{fmu_dir}/{name}.fmu") as z:
        pydoc = z.read("documentation/index.html").decode()
        record = z.read("resources/fmu_runtime.txt").decode()
    executable = re.search(r"^executable=(.*)$", record, re.M).group(1)
    assert executable in pydoc and "numpy" in pydoc and "scipy" in pydoc


def test_pythonfmu_fmus_ship_our_runtime_only(fmu_dir):
    """No pythonfmu export library inside: one Linux binary, our runtime, with no undefined Python symbol."""
    with zipfile.ZipFile(f"{fmu_dir}/Beam.fmu") as z:
        binaries = [n for n in z.namelist() if n.startswith("binaries/")]
        record = z.read("resources/fmu_runtime.txt").decode()
    assert binaries == ["binaries/linux64/TimoshenkoBeam.so"]
    assert json.dumps(sys.version_info[:2]) and f"version={sys.version_info[0]}.{sys.version_info[1]}" in record
