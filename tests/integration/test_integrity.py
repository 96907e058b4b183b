"""Runs that never lie: every way a run can end leaves honest, complete files (issue "Runs that never lie").

Each test asserts the exit code, the one-line message naming the thing, and the
state of the output folder afterwards (which files, energy.json's status, every
CSV row complete).
"""
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from fmus.packaging import files as disk
from orchestrator.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BASE = [sys.executable, "-m", "orchestrator"]


def csv_rows(path):
    """All rows of a results file, asserting that every one is complete (same fields, numbers, time increasing)."""
    text = open(path).read()
    assert text.endswith("\n"), f"{path}: last row not terminated"
    lines = text.splitlines()
    n = len(lines[0].split(","))
    rows = [[float(v) for v in line.split(",")] for line in lines[1:]]
    assert all(len(r) == n for r in rows), f"{path}: rows of different lengths"
    times = [r[0] for r in rows]
    assert all(b > a for a, b in zip(times, times[1:])), f"{path}: time not increasing"
    assert "-0," not in text.replace("e-0", "") and ",-0\n" not in text
    return rows


def energy(out):
    return json.loads((out / "energy.json").read_text())


def start_run(out, fmu_dir, scenario, *extra):
    return subprocess.Popen(BASE + ["run", scenario, "--out", str(out), "--fmu-dir", fmu_dir, *extra], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_running(proc, out, min_rows=200, timeout=60):
    """Wait until the run in ``out`` has written at least ``min_rows`` rows (energy.json: running)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        try:
            if energy(out)["status"] == "running" and (out / "results.csv").stat().st_size > min_rows * 300:
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    raise AssertionError("the run did not start")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_finishes_the_step_and_writes_everything(tmp_path, fmu_dir, scenario_path, sig, code):
    out = tmp_path / "run"
    proc = start_run(out, fmu_dir, scenario_path("closed_loop_step"), "--quiet")
    wait_running(proc, out)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == code, (proc.returncode, stderr)
    assert "Traceback" not in stderr and "egmentation" not in stderr
    e = energy(out)
    t = e["stopped_at"]
    assert f"interrupted by the user at t = {t:.10g} s ({signal.Signals(sig).name})" in stderr
    assert e["status"] == "interrupted" and e["complete"] is False and e["signal"] == signal.Signals(sig).name
    assert 0 < t < 100
    rows = csv_rows(out / "results.csv")
    assert rows[-1][0] == pytest.approx(t, abs=1e-12) and len(rows) == e["steps_done"] + 1
    assert csv_rows(out / "energy_history.csv")[-1][0] == pytest.approx(t, abs=1e-12)
    assert {"theta_b.png", "energy.png"} <= set(os.listdir(out))
    assert not (out / ".lock").exists()


def test_second_run_on_the_same_folder_is_refused(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "shared"
    first = start_run(out, fmu_dir, scenario_path("closed_loop_step"), "--quiet")
    wait_running(first, out)
    second = subprocess.run(BASE + ["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir,
                                    "--quiet", "--stop-time", "1"], cwd=ROOT, capture_output=True, text=True)
    first.send_signal(signal.SIGINT)
    first.communicate(timeout=60)
    assert second.returncode == 3
    msg = second.stderr.strip()
    assert len(msg.splitlines()) == 1 and "is in use by another run" in msg and f"pid {first.pid}" in msg
    # the first run's files are untouched by the second: one header, rows of one length, time increasing
    e = energy(out)
    assert e["pid"] == first.pid and e["status"] == "interrupted"
    rows = csv_rows(out / "results.csv")
    assert len(rows) == e["steps_done"] + 1
    assert not (out / "previous").exists()


def test_killed_run_leaves_consistent_files_and_the_next_run_moves_them_aside(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "stale"
    proc = start_run(out, fmu_dir, scenario_path("closed_loop_step"), "--quiet")
    wait_running(proc, out)
    proc.kill()
    proc.communicate()
    e = energy(out)
    assert e["status"] == "running" and e["complete"] is False    # never "complete" for a killed run
    killed_rows = csv_rows(out / "results.csv")                    # complete rows only (a partial last line is
    assert len(killed_rows) > 100                                  # not a row: the reader leaves it out)
    r = subprocess.run(BASE + ["run", scenario_path("closed_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir,
                               "--quiet", "--stop-time", "0.5"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    e = energy(out)
    assert e["status"] == "complete" and e["complete"] is True and e["steps_done"] == 50
    assert len(csv_rows(out / "results.csv")) == 51
    prev = out / "previous"
    assert json.loads((prev / "energy.json").read_text())["status"] == "running"
    assert (prev / "results.csv").exists() and not (out / ".lock").exists()


def test_stale_complete_results_are_moved_aside(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "old"
    out.mkdir()
    (out / "results.csv").write_text("time,x\n0,1\n")
    (out / "energy.json").write_text('{"complete": true}')
    (out / "theta_b.png").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    assert main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.2"]) == 0
    assert energy(out)["status"] == "complete" and len(csv_rows(out / "results.csv")) == 21
    assert sorted(os.listdir(out / "previous")) == [".previous-run", "energy.json", "results.csv", "theta_b.png"]
    assert (out / "notes.txt").read_text() == "mine"    # files the run does not own are left alone


def test_full_disk_patched_writer(tmp_path, fmu_dir, scenario_path, monkeypatch, capsys):
    """Writes that need new space fail with ENOSPC after a budget; overwriting a file's own bytes still works."""
    real = disk.write_all
    budget = {"left": 330_000}   # a first chunk of results.csv and of the energy history fit, the second results chunk does not

    def write_all(fd, data):
        st = os.fstat(fd)
        pos = os.lseek(fd, 0, os.SEEK_CUR)
        grow = max(0, pos + len(data) - st.st_size)
        if grow > budget["left"]:
            os.write(fd, bytes(data[:budget["left"] // 2]))  # a partial write, as a real full disk does
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        budget["left"] -= grow
        real(fd, data)

    monkeypatch.setattr(disk, "write_all", write_all)
    out = tmp_path / "full"
    code = main(["run", scenario_path("closed_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "100"])
    err = capsys.readouterr().err
    assert code == 1
    assert "No space left on device" in err and "results.csv" in err and "Traceback" not in err
    e = energy(out)
    assert e["status"] == "failed" and e["complete"] is False and "No space left on device" in e["error"]
    rows = csv_rows(out / "results.csv")
    assert 10 < len(rows) < 10_001 and e["stopped_at"] <= rows[-1][0] + 10   # rows kept up to the failure


def _unshare_ok():
    if not shutil.which("unshare"):
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt 2>/dev/null || "
                        "mount -t tmpfs -o size=64k tmpfs /tmp"], capture_output=True)
    return r.returncode == 0


needs_unshare = pytest.mark.skipif(not _unshare_ok(), reason="needs unshare with mount namespaces (a private tmpfs)")


@needs_unshare
def test_full_disk_real_tmpfs(tmp_path, fmu_dir, scenario_path):
    """A 300 KiB tmpfs (private mount namespace): results.csv fills it."""
    mnt, save = tmp_path / "mnt", tmp_path / "save"
    mnt.mkdir()
    script = (f"mount -t tmpfs -o size=300k tmpfs {mnt} && cd {ROOT} && "
              f"{sys.executable} -m orchestrator run {scenario_path('closed_loop_step')} --out {mnt}/out "
              f"--fmu-dir {fmu_dir} --quiet 2> {tmp_path}/err; echo $? > {tmp_path}/rc; cp -r {mnt}/out {save}")
    subprocess.run(["unshare", "-rm", "sh", "-c", script], check=True)
    err = (tmp_path / "err").read_text()
    assert (tmp_path / "rc").read_text().strip() == "1", err
    assert "No space left on device" in err and "Traceback" not in err
    e = json.loads((save / "energy.json").read_text())
    assert e["status"] == "failed" and e["complete"] is False and "No space left on device" in e["error"]
    assert len(csv_rows(save / "results.csv")) > 10


@needs_unshare
def test_read_only_folder(tmp_path, fmu_dir, scenario_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    script = (f"mount -t tmpfs -o ro tmpfs {ro} && cd {ROOT} && for cmd in "
              f"'run {scenario_path('open_loop_step')} --fmu-dir {fmu_dir} --out {ro}/x' 'build --out {ro}/f' "
              f"'reference --out {ro}/r' 'design --out {ro}/d' "
              f"'export-ssp {scenario_path('open_loop_step')} --fmu-dir {fmu_dir} --out {ro}/a.ssp'; do "
              f"{sys.executable} -m orchestrator $cmd 2>> {tmp_path}/err; echo $? >> {tmp_path}/rc; done")
    subprocess.run(["unshare", "-rm", "sh", "-c", script], check=True)
    err = (tmp_path / "err").read_text().splitlines()
    assert (tmp_path / "rc").read_text().split() == ["2"] * 5, err
    assert len(err) == 5 and all(line.startswith("error: --out ") and "is not writable" in line for line in err), err


def _bad_path_cases(tmp_path, fmu_dir, scenario_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    d = tmp_path / "a_dir"
    d.mkdir()
    ol = scenario_path("open_loop_step")
    run = ["run", ol, "--fmu-dir", fmu_dir, "--quiet", "--stop-time", "0.1"]
    return [
        (run + ["--out", str(f / "sub")], 2, f"--out {f}/sub: {f} is a file, not a folder"),
        (run + ["--out", str(f)], 2, f"--out {f}: exists and is not a folder"),
        (["run", ol, "--fmu-dir", str(f / "sub"), "--quiet", "--out", str(tmp_path / "o")], 2,
         f"--fmu-dir {f}/sub: {f} is a file, not a folder"),
        (["run", ol, "--fmu-dir", str(f), "--quiet", "--out", str(tmp_path / "o")], 2,
         f"--fmu-dir {f}: exists and is not a folder"),
        (["reference", "--out", str(f / "r")], 2, f"--out {f}/r: {f} is a file, not a folder"),
        (["reference", ol, "--out", str(f)], 2, f"--out {f}: exists and is not a folder"),
        (["design", "--out", str(f)], 2, f"--out {f}: exists and is not a folder"),
        (["build", "--out", str(f / "fmus")], 2, f"--out {f}/fmus: {f} is a file, not a folder"),
        (["export-ssp", ol, "--fmu-dir", fmu_dir, "--out", str(d)], 2, f"--out {d}: is a folder, expected a file"),
        (["export-ssp", ol, "--fmu-dir", fmu_dir, "--out", str(f / "x.ssp")], 2, f"{f} is a file, not a folder"),
        (["compare", str(tmp_path / "missing"), str(d)], 2, f"RUN_DIR {tmp_path}/missing: no such folder"),
        (["compare", str(d), str(f)], 2, f"RUN_DIR {d}: has no results.csv"),
        (["run", str(tmp_path / "none.toml")], 2, "cannot read the file"),
        (["run", str(d)], 2, "cannot read the file"),
    ]


def test_bad_paths_for_every_subcommand(tmp_path, fmu_dir, scenario_path, capsys):
    for argv, code, message in _bad_path_cases(tmp_path, fmu_dir, scenario_path):
        before = sorted(os.listdir(tmp_path))
        assert main(argv) == code, argv
        err = capsys.readouterr().err
        assert message in err, (argv, err)
        assert err.startswith("error: ") and "Traceback" not in err, err
        assert sorted(os.listdir(tmp_path)) == before, argv     # nothing created
    assert (tmp_path / "a_file").read_text() == "x"


def test_scenario_name_cannot_leave_the_results_folder(tmp_path, fmu_dir, scenario_path, monkeypatch):
    text = open(scenario_path("open_loop_step")).read().replace('name = "open_loop_step"', 'name = "../../../x"')
    path = tmp_path / "evil.toml"
    path.write_text(text)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    assert main(["run", str(path), "--fmu-dir", fmu_dir, "--quiet", "--stop-time", "0.05"]) == 0
    assert os.listdir(work) == ["results"] and os.listdir(work / "results") == ["x"]
    assert not (tmp_path / "x").exists()


def test_fmu_dir_with_other_fmus_is_not_overwritten(tmp_path, fmu_dir, scenario_path, capsys):
    mine = tmp_path / "mine"
    assert main(["build", "--set", "EI=2", "--out", str(mine)]) == 0
    before = {f: (mine / f).stat().st_mtime_ns for f in os.listdir(mine)}
    capsys.readouterr()
    out = tmp_path / "o"
    code = main(["run", scenario_path("open_loop_step"), "--fmu-dir", str(mine), "--out", str(out), "--quiet",
                 "--stop-time", "0.05"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert f"--fmu-dir {mine}: {mine}/Beam.fmu was built for plant" in err and "pass --rebuild" in err
    assert {f: (mine / f).stat().st_mtime_ns for f in os.listdir(mine)} == before and not out.exists()
    assert main(["run", scenario_path("open_loop_step"), "--fmu-dir", str(mine), "--out", str(out), "--quiet",
                 "--stop-time", "0.05", "--rebuild"]) == 0
    assert energy(out)["status"] == "complete"


def test_stop_time_not_a_multiple_of_the_step_ends_exactly_there(tmp_path, fmu_dir, scenario_path):
    from orchestrator.engine.master import run_system
    from orchestrator.spec.scenario import load_scenario

    out = tmp_path / "grid"
    res = run_system(load_scenario(scenario_path("closed_loop_step")), str(out), fmu_dir=fmu_dir, progress=False,
                     stop_time=0.105, step_size=0.01)
    rows = csv_rows(out / "results.csv")
    assert [r[0] for r in rows][-3:] == [0.09, 0.1, 0.105]     # exact, shortest-repr times
    e = energy(out)
    assert e["steps_done"] == 11 and e["final_step"] == pytest.approx(0.005) and e["stop_time"] == 0.105
    assert abs(e["total_residual"]) <= 1e-10 * e["energy_scale"]   # the shorter step is booked like any other
    assert res.history["time"][-1] == 0.105


@pytest.mark.parametrize("argv, message", [
    (["--stop-time", "1e300"], "stop time 1e+300 s with step size 0.01 s would take 1e+302 steps, more than the "
                               "limit of 1e+08"),
    (["--step-size", "1e-300", "--stop-time", "1"], "would take 1e+300 steps"),
    (["--stop-time", "10", "--max-steps", "100"], "would take 1e+03 steps, more than the limit of 100"),
])
def test_absurd_step_counts_refused_before_the_run(tmp_path, fmu_dir, scenario_path, capsys, argv, message):
    out = tmp_path / "o"
    assert main(["run", scenario_path("open_loop_step"), "--fmu-dir", fmu_dir, "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_unit_parameters_checked_against_types_and_ranges_before_the_run(tmp_path, fmu_dir, scenario_path):
    from orchestrator.engine.master import run_system
    from orchestrator.spec.toml import ScenarioError
    from orchestrator.spec.scenario import load_scenario

    text = open(scenario_path("open_loop_step")).read()
    text = text.replace('[units.beam]\nfmu = "Beam.fmu"', '[units.beam]\nfmu = "Beam.fmu"\n[units.beam.parameters]\n'
                        'N = 10.5\nEI = 0.0\nact_1_b = 2.0')
    text = text.replace('[units.object]\nfmu = "Object.fmu"', '[units.object]\nfmu = "Object.fmu"\n'
                        '[units.object.parameters]\nr1 = -1.0\nm_o = 1e-3')
    path = tmp_path / "bad_units.toml"
    path.write_text(text)
    lines = text.splitlines()
    at = {k: lines.index(k) + 1 for k in ("N = 10.5", "EI = 0.0", "act_1_b = 2.0", "r1 = -1.0")}
    out = tmp_path / "o"
    with pytest.raises(ScenarioError) as exc:
        run_system(load_scenario(str(path)), str(out), fmu_dir=fmu_dir, progress=False)
    msg = str(exc.value)
    for part in [f"units.beam.parameters.N (line {at['N = 10.5']}): must be an integer (an Integer parameter of beam)",
                 f"units.beam.parameters.EI (line {at['EI = 0.0']}): parameter EI (bending stiffness E*I) must be > 0",
                 f"units.beam.parameters.act_1_b (line {at['act_1_b = 2.0']}): actuator interval 1 [0, 2] must "
                 "satisfy 0 <= a < b <= L = 1",
                 f"units.object.parameters.r1 (line {at['r1 = -1.0']}): parameter r1 (object translational damping) "
                 "must be >= 0"]:
        assert part in msg, (part, msg)
    assert len(exc.value.problems) == 4 and not out.exists()


@pytest.mark.parametrize("argv, message", [
    (["model", "--set", "EI=1e308"], "(with --set EI=1e308)"),
    (["model", "--elements", "100000000"], "--elements 100000000: the dense 400000000 x 400000000 matrices need"),
    (["reference", "--stop-time", "1e300"], "would take 1e+302 steps, more than the limit of 1e+08"),
])
def test_numeric_failures_are_one_line_naming_the_option(tmp_path, capsys, argv, message):
    code = main(argv + (["--out", str(tmp_path / "r")] if argv[0] == "reference" else []))
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
