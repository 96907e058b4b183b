"""Run lifecycle pieces without FMUs: time grid, whole-row CSV, status file, lock, strict scenario schema."""
import errno
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fmus.packaging import files as disk
from orchestrator.store import csv as csv_store
from orchestrator.store import run_folder
from orchestrator.store.csv import CsvWriter, read_csv, read_csv_decimated
from orchestrator.spec.grid import GridError, TimeGrid, clip_step
from orchestrator.store.files import OutputBusy, OutputWriteError
from orchestrator.store.run_folder import RunOutput
from orchestrator.spec.toml import ScenarioError, toml_key_lines
from orchestrator.spec.scenario import parse_scenario

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


# ----------------------------------------------------------------- time grid
@pytest.mark.parametrize("stop, h, steps, final", [
    (100.0, 0.01, 10_000, None), (0.3, 0.1, 3, None), (1.005, 0.01, 101, 0.005), (0.05, 0.1, 1, 0.05),
    (2.0, 0.001, 2000, None), (1.0, 0.3, 4, 0.1),
])
def test_time_grid_ends_exactly_at_the_stop_time(stop, h, steps, final):
    g = TimeGrid(stop, h)
    assert g.steps == steps
    assert g.final_step == (None if final is None else pytest.approx(final, rel=1e-9))
    hs, ends = [], []
    for k in range(g.steps):
        tk, hk, t1 = g.step(k)
        assert tk == g.time(k) and abs(tk + hk - t1) <= 1e-12 * stop
        hs.append(hk)
        ends.append(t1)
    assert ends[-1] == stop and g.time(g.steps) == stop
    assert all(x == h for x in hs[:g.n_full])        # regular steps are bitwise h (cached factorisations stay valid)


def test_time_grid_points_are_the_decimal_times():
    g = TimeGrid(1.0, 0.01)
    assert [g.time(k) for k in (3, 7, 29)] == [0.03, 0.07, 0.29]


@pytest.mark.parametrize("stop, h, message", [
    (1e300, 0.01, "would take 1e+302 steps, more than the limit of 1e+08"),
    (1.0, 1e-300, "would take 1e+300 steps"),
    (float("inf"), 0.01, "stop time must be a finite number > 0"),
    (1.0, float("nan"), "step size must be a finite number > 0"),
    (1.0, -1.0, "step size must be a finite number > 0"),
])
def test_time_grid_refuses(stop, h, message):
    with pytest.raises(GridError, match=message.replace("+", r"\+").replace("(", r"\(")):
        TimeGrid(stop, h)


def test_time_grid_limit_is_configurable():
    with pytest.raises(GridError, match="would take 1e\\+03 steps, more than the limit of 100"):
        TimeGrid(10.0, 0.01, max_steps=100)
    assert TimeGrid(10.0, 0.01, max_steps=1000).steps == 1000


def test_clip_step_variable_steps_end_at_stop():
    t, stop, h, n = 0.0, 1.0, 0.037, 0
    while True:
        hk, t1, last = clip_step(t, h, stop)
        assert hk <= h * (1 + 1e-9)
        t, n = t1, n + 1
        if last:
            break
    assert t == stop and n == 28
    assert clip_step(0.9, 0.1 * (1 + 1e-12), 1.0) == (0.1 * (1 + 1e-12), 1.0, True)


# ----------------------------------------------------------------------- CSV
def test_csv_numbers_are_shortest_repr_and_never_negative_zero(tmp_path):
    p = tmp_path / "a.csv"
    w = CsvWriter(str(p), ["time", "x"], chunk=2)
    for row in ([0.0, -0.0], [0.03, 0.1 + 0.2], [3 * 0.01, -1e-300], [1.0, float("nan")]):
        w.append(row)
    w.close()
    assert p.read_text() == "time,x\n0.0,0.0\n0.03,0.30000000000000004\n0.03,-1e-300\n1.0,nan\n"
    assert np.isnan(read_csv(str(p))["x"][-1])


def test_csv_cut_back_to_the_last_complete_row_on_a_full_disk(tmp_path, monkeypatch):
    p = tmp_path / "a.csv"
    w = CsvWriter(str(p), ["time", "x"], chunk=3)
    for k in range(6):
        w.append([k, k * 0.5])
    real = disk.write_all

    def full(fd, data):
        os.write(fd, data[:7])       # a partial row reaches the disk, then ENOSPC
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(disk, "write_all", full)
    w.append([6, 3.0])
    w.append([7, 3.5])
    with pytest.raises(OutputWriteError, match=r"cannot write .*a.csv: No space left on device; the file ends at its "
                                               r"last complete row \(t = 5 s\)"):
        w.append([8, 4.0])
    w.close()                        # closing a failed writer writes nothing more and does not raise
    monkeypatch.setattr(disk, "write_all", real)
    assert p.read_text().splitlines()[-1] == "5.0,2.5" and p.read_text().endswith("\n")


def test_reader_ignores_a_partial_last_line(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("time,x\n0.0,1.0\n0.5,2.0\n1.0,3")     # killed while writing
    d = read_csv(str(p))
    assert d["time"].tolist() == [0.0, 0.5] and d["x"].tolist() == [1.0, 2.0]


def test_chunked_and_decimated_reading(tmp_path):
    p = tmp_path / "big.csv"
    t = np.arange(100_000) * 0.01
    y = np.sin(t)
    y[54_321] = 7.0                                      # a spike the decimation must keep
    w = CsvWriter(str(p), ["time", "y", "z"], chunk=5000)
    w.append_block(np.column_stack([t, y, -y]))
    w.close()
    full = read_csv(str(p), ["time", "y"])
    assert np.array_equal(full["y"], y)
    chunks = [a for _, a in csv_store.iter_csv(str(p), ["y"], block_bytes=1 << 14)]
    assert len(chunks) > 10 and np.array_equal(np.concatenate(chunks)[:, 0], y)
    dec = read_csv_decimated(str(p), ["time", "y", "z"], max_points=4000)
    assert len(dec["time"]) <= 4400 and np.all(np.diff(dec["time"]) >= 0)
    assert dec["y"].max() == 7.0 and dec["z"].min() == -7.0 and dec["time"][-1] == t[-1]


# ------------------------------------------------------------ status and lock
def test_status_file_running_then_final(tmp_path):
    out = tmp_path / "o"
    ro = RunOutput(str(out))
    ro.open({"scenario": "s.toml", "stop_time": 1.0})
    raw = (out / "energy.json").read_bytes()
    assert len(raw) == run_folder.STATUS_RESERVE     # room for the final status on a full disk
    e = json.loads(raw)
    assert e["status"] == "running" and e["complete"] is False and e["pid"] == os.getpid()
    ro.update(t=0.5, steps_done=50)
    assert json.loads((out / "energy.json").read_text())["t"] == 0.5
    ro.finish({"complete": True, "status": "complete", "total_residual": 0.0})
    e = json.loads((out / "energy.json").read_text())
    assert e["status"] == "complete" and e["scenario"] == "s.toml" and "ended" in e and "updated" not in e
    assert not list(out.glob("*.tmp"))
    ro.release()
    assert not (out / ".lock").exists()


def test_final_status_written_in_place_when_the_disk_is_full(tmp_path, monkeypatch):
    out = tmp_path / "o"
    ro = RunOutput(str(out))
    ro.open({"scenario": "s.toml"})

    def no_new_files(path, obj, pad_to=0):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(run_folder, "write_json_atomic", no_new_files)
    ro.finish({"complete": False, "status": "failed", "error": "cannot write results.csv", "stopped_at": 3.25,
               "bonds": {f"b{i}": 0.0 for i in range(500)}})
    e = json.loads((out / "energy.json").read_text())
    assert e["status"] == "failed" and e["stopped_at"] == 3.25 and "bonds" not in e
    assert "cannot write results.csv; the full energy report could not be written: No space left" in e["error"]
    ro.release()


def test_lock_refuses_a_second_holder_and_names_the_first(tmp_path):
    out = tmp_path / "o"
    a = RunOutput(str(out))
    a.open({})
    b = RunOutput(str(out))
    with pytest.raises(OutputBusy, match=f"--out {out}: the folder is in use by another run or sweep \\(pid {os.getpid()} "):
        b.open({})
    assert json.loads((out / "energy.json").read_text())["pid"] == os.getpid()
    a.release()
    b.open({})
    b.release()


# ------------------------------------------------------------- strict schema
STRICT = '''# stop_time = "in a comment"
name = "strict"
[simulation]
stop_time = 10
step_size = true
record = ["beam.H",
          "beam.v_b"]
algorithm = 3

[build]
elements = 10.7
order = "4"
state_weight = false
passivity = "always"
[build.parameters]
EI = -1.0
K = "stiff"
rho = 0
bogus = 1

[units.beam]
fmu = "Beam.fmu"
[units.beam.parameters]
w_tip_0 = true

[units.object]
fmu = "Object.fmu"

[[bonds]]
a = ["beam.v_b", "beam.F_b"]
b = ["object.F", "object.v"]

[[bonds]]
a = ["beam.w_b", "beam.T_b"]
b = ["object.T", "object.w"]
sign = true

[[sources]]
input = "beam.tau_1"
conjugate = "beam.y_1"
value = false
'''


def test_wrong_types_all_reported_with_the_right_lines():
    with pytest.raises(ScenarioError) as exc:
        parse_scenario("strict.toml", STRICT)
    msg = str(exc.value)
    lines = STRICT.splitlines()

    def line(text, after=0):
        return next(i for i, ln in enumerate(lines, start=1) if i > after and ln.startswith(text))

    expected = [
        f"simulation.step_size (line {line('step_size')}): must be a finite number; got true (a boolean)",
        f"simulation.algorithm (line {line('algorithm')}): must be a string (one of jacobi, gauss-seidel, implicit); "
        "got 3",
        f"build.elements (line {line('elements')}): must be an integer >= 1; got 10.7",
        f"build.order (line {line('order')}): must be an integer >= 1; got '4'",
        f"build.state_weight (line {line('state_weight')}): must be a finite number; got false (a boolean)",
        f"build.passivity (line {line('passivity')}): must be one of check, enforce; got 'always'",
        f"build.parameters.EI (line {line('EI')}): parameter EI (bending stiffness E*I) must be > 0",
        f"build.parameters.K (line {line('K =')}): must be a finite number; got 'stiff'",
        f"build.parameters.rho (line {line('rho')}): parameter rho (beam mass per unit length) must be > 0",
        f"build.parameters.bogus (line {line('bogus')}): unknown plant parameter",
        f"units.beam.parameters.w_tip_0 (line {line('w_tip_0')}): must be a finite number; got true (a boolean)",
        f"bonds[2].sign (line {line('sign')}): must be the integer +1 or -1; got true (a boolean)",
        f"sources[1].value (line {line('value')}): must be a finite number; got false (a boolean)",
    ]
    for part in expected:
        assert part in msg, (part, msg)
    assert len(exc.value.problems) == len(expected)
    assert "strict.toml: 13 problem(s)" in msg


def test_key_lines_skip_comments_multiline_values_and_count_table_arrays():
    lines = toml_key_lines(STRICT)
    text = STRICT.splitlines()
    at = lambda start, n=1: [i for i, ln in enumerate(text, start=1) if ln.startswith(start)][n - 1]  # noqa: E731
    assert lines[("simulation", "stop_time")] == at("stop_time") == 4     # not the comment on line 1
    assert lines[("simulation", "algorithm")] == at("algorithm") == 8     # after a two-line array
    assert lines[("bonds", 1, "sign")] == at("sign") and lines[("bonds", 0)] == at("[[bonds]]")
    assert lines[("bonds", 1)] == at("[[bonds]]", 2) and lines[("bonds", 1, "a")] == at("a = ", 2)
    assert lines[("units", "beam", "parameters", "w_tip_0")] == at("w_tip_0")
    assert lines[("sources", 0, "value")] == at("value")


def test_shipped_scenarios_still_valid():
    for name in ("open_loop_step", "closed_loop_step", "free_vibration", "steel_strip_free_vibration"):
        path = os.path.join(ROOT, "scenarios", f"{name}.toml")
        parse_scenario(path, open(path).read())


# ------------------------------------------------------------------- CLI output
def test_console_script_prints_its_own_name(tmp_path):
    script = tmp_path / "timoshenko-cosim"
    script.write_text(f"#!{sys.executable}\nimport sys\nfrom orchestrator.cli import main\nsys.exit(main())\n")
    script.chmod(0o755)
    r = subprocess.run([str(script), "--help"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.startswith("usage: timoshenko-cosim ")
    r = subprocess.run([sys.executable, "-m", "orchestrator", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert r.stdout.startswith("usage: python -m orchestrator ")


def test_progress_plain_lines_when_not_a_terminal():
    from orchestrator.engine.master import Progress

    buf = io.StringIO()
    p = Progress(10.0, True, stream=buf, every=0.0)
    p.update(2.5, p.started + 1.0)
    p.update(5.0, p.started + 2.0)
    p.close(10.0)
    text = buf.getvalue()
    assert "\r" not in text and text.endswith("\n")
    out = text.splitlines()
    assert out[0].startswith("  t = 2.5 / 10 s (25.0 %)") and len(out) == 3


def test_progress_bar_on_a_terminal():
    from orchestrator.engine.master import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    buf = Tty()
    p = Progress(10.0, True, stream=buf)
    p.update(5.0, p.started)
    p.close(10.0)
    assert p.bar is not None and "100%" in buf.getvalue()


def test_foreign_or_other_plant_fmus_are_conflicts(tmp_path):
    import zipfile

    from fmus.parameters import PlantParameters
    from orchestrator.engine.units import _fmu_conflicts

    design = {"order": 4, "state_weight": 1.0, "input_weight": 1e-3, "passivity": "check"}
    with zipfile.ZipFile(tmp_path / "Beam.fmu", "w") as z:
        z.writestr("modelDescription.xml", "<fmiModelDescription/>")
    other = PlantParameters(EI=2.0)
    with zipfile.ZipFile(tmp_path / "Object.fmu", "w") as z:
        z.writestr("resources/build_info.json", json.dumps({"parameters": other.to_dict(),
                                                            "fingerprint": other.fingerprint()}))
    same = PlantParameters()
    with zipfile.ZipFile(tmp_path / "Controller.fmu", "w") as z:
        z.writestr("resources/build_info.json", json.dumps({"parameters": same.to_dict(), "controller": {
            "design": {"order": 6, "state_weight": 1.0, "input_weight": 1e-3}}}))
    found = _fmu_conflicts(str(tmp_path), ["Beam", "Object", "Controller", "BeamClamped"], same, design)
    assert found == [f"{tmp_path}/Beam.fmu was not built by this suite (no build_info.json)",
                     f"{tmp_path}/Object.fmu was built for plant {other.fingerprint()}, the scenario asks for plant "
                     f"{same.fingerprint()}",
                     f"{tmp_path}/Controller.fmu has a controller designed with order = 6, the scenario asks for "
                     "order = 4"]


def test_static_feedback_controller_order_is_not_a_conflict(tmp_path):
    """A static-feedback Controller records order 0 whatever [build] order says (it has none); another
    synthesis or another static setting still is a conflict."""
    import zipfile

    from fmus.parameters import PlantParameters
    from orchestrator.engine.units import _fmu_conflicts

    same = PlantParameters()
    with zipfile.ZipFile(tmp_path / "Controller.fmu", "w") as z:
        z.writestr("resources/build_info.json", json.dumps({"parameters": same.to_dict(), "controller": {
            "design": {"order": 0, "synthesis": "static", "input_weight": 0.1}}}))
    assert _fmu_conflicts(str(tmp_path), ["Controller"], same,
                          {"order": 4, "synthesis": "static", "input_weight": 0.1}) == []
    assert _fmu_conflicts(str(tmp_path), ["Controller"], same,
                          {"order": 4, "synthesis": "static", "input_weight": 0.2}) == [
        f"{tmp_path}/Controller.fmu has a controller designed with input_weight = 0.1, the scenario asks for "
        "input_weight = 0.2"]
    assert _fmu_conflicts(str(tmp_path), ["Controller"], same, {"order": 4, "synthesis": "paper"}) == [
        f"{tmp_path}/Controller.fmu has a controller designed with order = 0, synthesis = static, the scenario "
        "asks for order = 4, synthesis = paper"]


def test_status_update_on_a_full_disk_is_a_write_error(tmp_path, monkeypatch):
    ro = RunOutput(str(tmp_path / "o"))
    ro.open({})

    def full(path, obj, pad_to=0):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(run_folder, "write_json_atomic", full)
    with pytest.raises(OutputWriteError, match="cannot write .*energy.json: No space left on device"):
        ro.update(t=1.0)
    ro.release()


@pytest.mark.parametrize("stop,h", [(100.0, 0.01), (1.0, 0.3), (0.7, 0.1), (10.0, 0.003), (5.0, 1 / 3)])
def test_time_grid_points_are_the_times_of_each_step(stop, h):
    """The step loop takes its communication points a block at a time: the same floats as time(k)."""
    g = TimeGrid(stop, h, 1e8)
    assert g.points(0, g.steps) == [g.time(k) for k in range(g.steps + 1)]
    assert g.points(0, g.steps)[-1] == stop
    k0 = g.steps // 2
    assert g.points(k0, g.steps) == [g.time(k) for k in range(k0, g.steps + 1)]
