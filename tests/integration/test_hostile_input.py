"""Hostile input, round two: symlinks, hang-ups, foreign files, concurrent sweeps, scheduler handshakes, corrupt
FMUs, sweep axes, standard JSON and file-naming errors (issue "Hostile input, round two").

Each test reproduces one defect as it was tried (real symbolic links to a file outside the folder, a real
listening socket that never answers, real signals on real subprocesses, two concurrent sweeps) and asserts the
exit code, the one-line message naming the thing, and that nothing of the user's was touched.
"""
import http.server
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile

import numpy as np
import pytest

from orchestrator.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BASE = [sys.executable, "-m", "orchestrator"]
CLOSED = os.path.join(ROOT, "scenarios", "closed_loop_step.toml")


def _victim(tmp_path, text="precious\n"):
    v = tmp_path / "outside" / "victim.txt"
    v.parent.mkdir(exist_ok=True)
    v.write_text(text)
    return v


def _one_line(err):
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def _energy(out):
    return json.loads((out / "energy.json").read_text())


def _wait(cond, proc, timeout=120, what="the condition"):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


# ------------------------------------------------------------------ symbolic links
def test_planted_lock_link_is_not_followed(tmp_path, fmu_dir, scenario_path, capsys):
    out = tmp_path / "shared"
    out.mkdir()
    victim = _victim(tmp_path)
    os.symlink(victim, out / ".lock")
    code = main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.1"])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and ".lock is a symbolic link" in line
    assert victim.read_text() == "precious\n" and os.path.islink(out / ".lock")
    assert not (out / "energy.json").exists()


@pytest.mark.parametrize("name", ["results.csv", "energy_history.csv", "energy.json.tmp", "summary.json.tmp",
                                  "theta_b.png.tmp"])
def test_planted_result_links_are_never_written_through(tmp_path, fmu_dir, scenario_path, capsys, name):
    out = tmp_path / "shared"
    out.mkdir()
    victim = _victim(tmp_path)
    if not name.endswith(".tmp"):    # a link where an earlier run's file would be: refused, nothing moved
        (out / "energy.json").write_text('{"complete": true, "status": "complete"}')
    os.symlink(victim, out / name)
    code = main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.1"])
    err = capsys.readouterr().err
    assert victim.read_text() == "precious\n"
    if name.endswith(".tmp"):        # stale temporaries (links included) are removed, never followed
        assert code == 0, err
        assert not os.path.lexists(out / name)
    else:
        assert code == 2 and f"{name} there is a symbolic link" in _one_line(err)
        assert os.path.islink(out / name) and not (out / "previous").exists()


def test_fmu_folder_checksum_link_is_not_followed(tmp_path):
    from fmus.parameters import PlantParameters
    from fmus.packaging.build import build_fmus

    d = tmp_path / "fmus"
    d.mkdir()
    victim = _victim(tmp_path)
    os.symlink(victim, d / "Object.fmu.sha256")
    os.symlink(victim, d / "Object.fmu.build-hash")
    build_fmus(PlantParameters(), 4, str(d), names=["Object"], force=True)
    assert victim.read_text() == "precious\n"
    assert not os.path.islink(d / "Object.fmu.sha256") and "Object.fmu" in (d / "Object.fmu.sha256").read_text()


def test_export_ssp_refuses_a_device_or_a_link(tmp_path, fmu_dir, scenario_path, capsys):
    victim = _victim(tmp_path)
    link = tmp_path / "x.ssp"
    os.symlink(victim, link)
    assert main(["export-ssp", scenario_path("closed_loop_step"), "--fmu-dir", fmu_dir, "--out", str(link)]) == 2
    assert "is a symbolic link" in _one_line(capsys.readouterr().err) and victim.read_text() == "precious\n"
    assert main(["export-ssp", scenario_path("closed_loop_step"), "--fmu-dir", fmu_dir, "--out", "/dev/full"]) == 2
    assert "/dev/full: exists and is not a regular file" in _one_line(capsys.readouterr().err)


# ------------------------------------------------------------- the user's own files
def test_user_file_named_previous_is_kept(tmp_path, fmu_dir, scenario_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.csv").write_text("time,x\n0,1\n")
    (out / "energy.json").write_text('{"complete": true}')
    (out / "previous").write_text("my notes, not a folder of results\n")
    code = main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.1"])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and "previous there is a file" in line and "will not replace it" in line
    assert (out / "previous").read_text() == "my notes, not a folder of results\n"
    assert (out / "results.csv").read_text() == "time,x\n0,1\n"      # nothing moved either
    # a previous/ folder of the user's own files: the same
    (out / "previous").unlink()
    (out / "previous").mkdir()
    (out / "previous" / "thesis.tex").write_text("chapter 1")
    assert main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.1"]) == 2
    assert "does not hold an earlier run's files" in _one_line(capsys.readouterr().err)
    assert (out / "previous" / "thesis.tex").read_text() == "chapter 1"
    # the previous/ a run made is replaced by the next one
    shutil.rmtree(out / "previous")
    for _ in range(2):
        assert main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                     "--stop-time", "0.1"]) == 0
    assert (out / "previous" / ".previous-run").exists() and (out / "previous" / "energy.json").exists()


def test_result_names_not_written_by_a_run_are_not_moved(tmp_path, fmu_dir, scenario_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.csv").write_text("my own table\n")
    code = main(["run", scenario_path("open_loop_step"), "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                 "--stop-time", "0.1"])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and "no energy.json of a run" in line and "results.csv" in line
    assert (out / "results.csv").read_text() == "my own table\n" and not (out / "previous").exists()


def test_over_long_paths_leave_no_folders(tmp_path, scenario_path, capsys):
    deep = tmp_path / "a" / "b" / ("x" * 300) / "c"
    assert main(["run", scenario_path("open_loop_step"), "--out", str(deep), "--quiet"]) == 2
    assert "more than the 255" in _one_line(capsys.readouterr().err)
    assert os.listdir(tmp_path) == []
    long_total = tmp_path.joinpath(*(["d" * 200] * 25))
    assert main(["reference", "--out", str(long_total)]) == 2
    assert "exceed" in _one_line(capsys.readouterr().err)
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------ signals
def test_sighup_ends_a_run_like_sigint(tmp_path, fmu_dir, scenario_path):
    out = tmp_path / "hup"
    proc = subprocess.Popen(BASE + ["run", scenario_path("closed_loop_step"), "--out", str(out), "--fmu-dir",
                                    fmu_dir, "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)

    def running():
        try:
            return _energy(out)["status"] == "running" and (out / "results.csv").stat().st_size > 60000
        except (OSError, ValueError, KeyError):
            return False
    _wait(running, proc, what="the run")
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 129, err
    e = _energy(out)
    assert e["status"] == "interrupted" and e["signal"] == "SIGHUP" and e["complete"] is False
    assert "interrupted by the user" in err and "Traceback" not in err
    assert {"theta_b.png", "energy.png"} <= set(os.listdir(out)) and not (out / ".lock").exists()


def test_sigint_during_the_twin_run_exits_130(tmp_path, fmu_dir):
    out = tmp_path / "twin"
    proc = subprocess.Popen(BASE + ["run", CLOSED, "--out", str(out), "--fmu-dir", fmu_dir, "--quiet",
                                    "--stop-time", "40"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    twin = out / "open_loop_step"

    def twin_running():
        try:
            return _energy(twin)["status"] == "running" and (twin / "results.csv").stat().st_size > 20000
        except (OSError, ValueError, KeyError):
            return False
    _wait(twin_running, proc, timeout=240, what="the twin run")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "failed" not in err and "Traceback" not in err
    assert _energy(out)["status"] == "complete"                        # the run itself finished
    assert _energy(twin)["status"] == "interrupted" and _energy(twin)["signal"] == "SIGINT"
    assert not (out / ".lock").exists() and not (twin / ".lock").exists()


def test_sigint_during_export_ssp_verify_exits_130(tmp_path, fmu_dir):
    ssp = tmp_path / "x.ssp"
    proc = subprocess.Popen(BASE + ["export-ssp", CLOSED, "--fmu-dir", fmu_dir, "--out", str(ssp), "--verify"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait(lambda: ssp.exists(), proc, what="the archive")
    time.sleep(2.0)                         # the verification run is stepping now (it takes about 20 s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, (out, err)
    assert "verification FAILED" not in err and "verification interrupted" in err and "Traceback" not in err


# ------------------------------------------------------------------------ sweeps
SWEEP = f"""
name = "hostile"
scenario = "{CLOSED}"
[simulation]
stop_time = 20.0
step_size = 0.05
[axes]
m_o = {{ values = [0.5, 1.0, 1.5, 2.0], relative = true }}
[[designs]]
label = "a"
[[designs]]
label = "b"
input_weight = 0.2
"""


def test_two_concurrent_sweeps_and_sigterm(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP)
    out = tmp_path / "out"
    first = subprocess.Popen(BASE + ["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait(lambda: (out / ".lock").exists() and (out / "sweep_state.json").exists(), first, what="the first sweep")
    second = subprocess.run(BASE + ["sweep", str(path), "--out", str(out), "--workers", "1", "--quiet"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert second.returncode == 3, second.stderr
    line = [ln for ln in second.stderr.splitlines() if ln.startswith("error")]
    assert len(line) == 1 and "Traceback" not in second.stderr
    assert "in use by another run or sweep" in line[0] and f"pid {first.pid}" in line[0] and "sweep" in line[0]
    first.send_signal(signal.SIGTERM)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 143, err
    assert "sweep interrupted (SIGTERM)" in err and "Traceback" not in err
    s = json.loads((out / "sweep.json").read_text())
    assert s["status"] == "interrupted" and s["signal"] == "SIGTERM" and s["complete"] is False
    assert not (out / ".lock").exists()
    recs = [json.loads(x) for x in (out / "records.jsonl").read_text().splitlines()] \
        if (out / "records.jsonl").exists() else []
    assert len(recs) == len({r["key"] for r in recs}) < 8          # every record once, none from the second


@pytest.fixture
def silent_listener():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)                 # accepts into the backlog, never reads or writes
    yield srv.getsockname()[1]
    srv.close()


def _small_sweep(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(SWEEP)
    return str(path)


def test_scheduler_that_never_answers_fails_within_the_timeout(tmp_path, silent_listener, monkeypatch, capsys):
    from orchestrator.commands.sweep import cluster as sweep

    monkeypatch.setattr(sweep, "HANDSHAKE_TIMEOUT", 1.0)
    t0 = time.perf_counter()
    code = main(["sweep", _small_sweep(tmp_path), "--out", str(tmp_path / "o"), "--scheduler",
                 f"tcp://127.0.0.1:{silent_listener}", "--quiet"])
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert code == 2 and len(line) == 1 and "Traceback" not in err
    assert f"127.0.0.1:{silent_listener}" in line[0] and "sent nothing within 1 s" in line[0]
    assert wall < 30


def test_scheduler_that_is_an_http_server(tmp_path, capsys):
    srv = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        from orchestrator.commands.sweep import cluster as sweep

        old, sweep.HANDSHAKE_TIMEOUT = sweep.HANDSHAKE_TIMEOUT, 1.0
        try:
            code = main(["sweep", _small_sweep(tmp_path), "--out", str(tmp_path / "o"), "--scheduler",
                         f"tcp://127.0.0.1:{srv.server_port}", "--quiet"])
        finally:
            sweep.HANDSHAKE_TIMEOUT = old
    finally:
        srv.shutdown()
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert code == 2 and len(line) == 1 and "an HTTP server answered" in line[0] and "HTTP/1." in line[0]


def test_garbage_scheduler_file_and_refused_port(tmp_path, capsys):
    f = tmp_path / "sched.json"
    f.write_bytes(os.urandom(200))
    assert main(["sweep", _small_sweep(tmp_path), "--out", str(tmp_path / "o"), "--scheduler", str(f)]) == 2
    line = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(line) == 1 and f"--scheduler {f}: not a Dask scheduler file" in line[0]
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                      # nothing listens there now
    assert main(["sweep", _small_sweep(tmp_path), "--out", str(tmp_path / "o"), "--scheduler",
                 f"tcp://127.0.0.1:{port}"]) == 2
    line = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(line) == 1 and "cannot connect" in line[0]


def test_workers_bounded_by_the_machine(tmp_path, capsys):
    from orchestrator.commands.sweep import max_workers

    n, why = max_workers()
    assert 1 <= n <= (os.cpu_count() or 1) and "core" in why
    assert main(["sweep", _small_sweep(tmp_path), "--out", str(tmp_path / "o"), "--workers", "1000"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--workers 1000: this machine can run at most {n} sweep worker" in line
    assert not (tmp_path / "o").exists()


def test_sweep_axes_validated_like_the_scenario_keys(tmp_path):
    from orchestrator.spec.sweep import SweepError, parse_sweep

    text = f"""
name = "axes"
scenario = "{CLOSED}"
[axes]
step_size = [0.0, -0.01, 1e-300]
log = [1, 2]
backend = ["quantum", "native"]
input_weight = [0.1, 0.0]
"""
    with pytest.raises(SweepError) as exc:
        parse_sweep(str(tmp_path / "a.toml"), text)
    got = "\n".join(exc.value.problems)
    for needle in ("axes.step_size.values[1] (line 5): must be > 0; got 0",
                   "axes.step_size.values[2] (line 5): must be > 0; got -0.01",
                   "axes.log (line 6): unknown axis",
                   "axes.backend.values[1] (line 7): must be one of pythonfmu, native; got 'quantum' (as build.backend)",
                   "axes.input_weight.values[2] (line 8): must be > 0; got 0 (as build.input_weight)"):
        assert needle in got, (needle, got)
    assert "log" not in got.split("the design settings ")[-1].split(";")[0]
    # 1e-300 alone: the run's own step limit, before any sample runs
    with pytest.raises(SweepError, match=r"axes.step_size.*would take 1e\+302 steps.*at most 1e\+06 steps"):
        parse_sweep(str(tmp_path / "a.toml"), f'scenario = "{CLOSED}"\n[axes]\nstep_size = [0.01, 1e-300]\n')


def test_a_million_samples_refused_at_once(tmp_path):
    from orchestrator.spec.sweep import MAX_SAMPLES, SweepError, parse_sweep

    text = f"""
scenario = "{CLOSED}"
[sampling]
method = "monte-carlo"
samples = 1000000
[axes]
m_o = {{ distribution = "uniform", low = 0.5, high = 2.0, relative = true }}
"""
    t0 = time.perf_counter()
    with pytest.raises(SweepError, match=f"1000000 samples, more than the limit of {MAX_SAMPLES}"):
        parse_sweep(str(tmp_path / "m.toml"), text)
    assert time.perf_counter() - t0 < 20      # refused before the table is formed (was 138 s and 1.7 GB)


def test_tampered_or_random_records_are_ignored_with_a_warning(tmp_path):
    from orchestrator.commands.sweep import _read_records
    from orchestrator.spec.sweep import load_sweep

    spec = load_sweep(_small_sweep(tmp_path))
    s0, s1 = spec.samples[0], spec.samples[1]
    good = {"index": s0.index, "key": s0.key, "design": "a", "status": "ok", "error": "", "stable": True,
            "tail_ratio": 0.1, "growth_rate": None, "nonfinite": {"growth_rate": "-inf"},
            **{f"axis:{k}": v for k, v in s0.axes.items()}}
    bad = dict(good, key=s1.key, index=s1.index, stable="yes", **{f"axis:{k}": v for k, v in s1.axes.items()})
    p = tmp_path / "records.jsonl"
    p.write_bytes(json.dumps(good).encode() + b"\n" + json.dumps(bad).encode() + b"\n" + os.urandom(300)
                  + b"\n" + b'{"key": "nope"}\n')
    warnings = []
    recs = _read_records(str(p), {s.key: s for s in spec.samples}, warn=warnings.append)
    assert list(recs) == [s0.key] and recs[s0.key]["growth_rate"] == -np.inf
    assert len(warnings) == 1 and str(p) in warnings[0] and "line 2: stable = 'yes' is not true/false" in warnings[0]


# ------------------------------------------------------------------ corrupt FMUs
def _rewrite(src, dst, change):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            data = change(item.filename, zin.read(item.filename))
            if data is not None:
                zout.writestr(item, data)


@pytest.mark.parametrize("case, message", [
    ("no binaries", "has no binary for this platform (binaries/linux64/"),
    ("random so", "is not a shared library (no ELF header)"),
    ("other platform", "has no binary for this platform"),
    ("crc", "corrupt"),
    ("bomb", "more than the limit of 1 MiB"),
    ("not a zip", "not a readable FMU (corrupt zip archive"),
])
def test_corrupt_fmus_refused_before_the_folder_is_taken(tmp_path, fmu_dir, scenario_path, capsys, monkeypatch,
                                                         case, message):
    d = tmp_path / "fmus"            # FMUs the scenario names by path: used as they are, never rebuilt
    shutil.copytree(fmu_dir, d)
    text = open(CLOSED).read().replace('compare_with = "open_loop_step.toml"', "")
    for name in ("Beam", "Object", "Controller"):
        text = text.replace(f'fmu = "{name}.fmu"', f'fmu = "fmus/{name}.fmu"')
    scen = tmp_path / "s.toml"
    scen.write_text(text)
    beam = d / "Beam.fmu"
    src = tmp_path / "orig.fmu"
    shutil.move(beam, src)
    if case == "no binaries":
        _rewrite(src, beam, lambda n, b: None if n.startswith("binaries/") else b)
    elif case == "random so":
        _rewrite(src, beam, lambda n, b: os.urandom(len(b)) if n.endswith(".so") else b)
    elif case == "other platform":
        _rewrite(src, beam, lambda n, b: b if not n.startswith("binaries/") else None)
        with zipfile.ZipFile(beam, "a") as z:
            z.writestr("binaries/win64/Beam.dll", b"MZ" + os.urandom(100))
    elif case == "crc":
        shutil.copy(src, beam)
        with zipfile.ZipFile(beam) as z:
            info = z.getinfo("modelDescription.xml")
        raw = bytearray(beam.read_bytes())
        at = info.header_offset + 30 + len(info.filename) + len(info.extra) + 10
        raw[at] ^= 0xFF
        beam.write_bytes(bytes(raw))
    elif case == "bomb":
        monkeypatch.setenv("TIMOSHENKO_COSIM_MAX_FMU_MB", "1")
        shutil.copy(src, beam)
        with zipfile.ZipFile(beam, "a", zipfile.ZIP_DEFLATED) as z:
            z.writestr("resources/zeros.bin", b"\0" * (3 * 2 ** 20))
    else:
        beam.write_bytes(os.urandom(5000))
    out = tmp_path / "out"
    code = main(["run", str(scen), "--out", str(out), "--quiet", "--stop-time", "0.1"])
    err = capsys.readouterr().err
    line = _one_line(err)
    assert code == 2 and str(beam) in line and message in line, line
    assert "internal error" not in line and not out.exists()


def test_partial_extraction_is_removed(tmp_path, fmu_dir, monkeypatch):
    from orchestrator.engine.fmu_check import FmuFileError, safe_extract

    src = os.path.join(fmu_dir, "Beam.fmu")
    monkeypatch.setenv("TIMOSHENKO_COSIM_MAX_FMU_MB", "0.2")
    d = tmp_path / "x"
    d.mkdir()
    with pytest.raises(FmuFileError, match="partial extraction was removed"):
        safe_extract(src, str(d))
    assert not d.exists()
    monkeypatch.delenv("TIMOSHENKO_COSIM_MAX_FMU_MB")
    e = safe_extract(src, str(tmp_path / "y"))
    assert os.path.isfile(os.path.join(e, "modelDescription.xml"))


# -------------------------------------------------------------- small things
def test_reference_step_larger_than_the_stop_time(tmp_path, capsys):
    assert main(["reference", "--stop-time", "0.5", "--step-size", "1", "--out", str(tmp_path / "r")]) == 2
    assert "--step-size 1 s is larger than the stop time 0.5 s" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


def test_compare_json_is_standard_and_csv_errors_name_file_and_line(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "results.csv").write_text("time,x\n0,1\n1,inf\n")
    (b / "results.csv").write_text("time,x\n0,1\n1,2\n")
    assert main(["compare", str(a), str(b), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"bare {c} in JSON"))
    assert rows[0]["max_abs"] is None and rows[0]["nonfinite"]["max_abs"] == "inf"
    for text, needle in ((b"time,x\n0,1\n1,2,3\n", "(line 3): 3 fields, the header has 2"),
                         (b"time,x\n0,1\n1,abc\n", "(line 3): not a row of numbers"),
                         (b"time,x\n0,1\n\xff\xfe\x00\x01,2\n", "(line 3): not text"),
                         (b"\x89PNG\r\n\x1a\n\x00\x00", "(line 1)")):
        (a / "results.csv").write_bytes(text)
        assert main(["compare", str(a), str(b)]) == 2
        line = _one_line(capsys.readouterr().err)
        assert str(a / "results.csv") in line and needle in line, line


@pytest.mark.parametrize("data, needle", [
    (b"\xef\xbb\xbfname = 'x'\n", "line 1: the file starts with a UTF-8 byte-order mark"),
    (b"name = 'x'\ndescription = '\xff\xfe'\n", "line 2: not valid UTF-8 (byte 0xff"),
    (b"x = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deeply"),
])
def test_scenario_encoding_and_nesting_one_clear_line(tmp_path, capsys, data, needle):
    p = tmp_path / "s.toml"
    p.write_bytes(data)
    assert main(["run", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(p) in err and "Traceback" not in err and "recursion depth" not in err
    q = tmp_path / "w.toml"
    q.write_bytes(data)
    assert main(["sweep", str(q), "--out", str(tmp_path / "o")]) == 2
    assert needle in capsys.readouterr().err


def test_full_standard_output_is_an_error(tmp_path):
    r = subprocess.run(BASE + ["model", "--json"], cwd=ROOT, stdout=open("/dev/full", "w"), stderr=subprocess.PIPE,
                       text=True)
    assert r.returncode == 1 and "cannot write the standard output: No space left on device" in r.stderr


def test_energy_figure_of_a_diverged_run(tmp_path, fmu_dir, scenario_path, capsys):
    """Jacobi at 0.2 s with the watchdog off diverges until a unit refuses at t = 637 s (H ~ 9e307 J): the
    energy figure raised OverflowError ("numerical failure") instead of being drawn."""
    out = tmp_path / "div"
    code = main(["run", scenario_path("closed_loop_step"), "--algorithm", "jacobi", "--step-size", "0.2",
                 "--watchdog", "off", "--stop-time", "1000", "--out", str(out), "--fmu-dir", fmu_dir, "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and "numerical failure" not in err and "OverflowError" not in err, err
    assert _energy(out)["status"] == "failed"
    assert (out / "energy.png").read_bytes()[:4] == b"\x89PNG" and (out / "theta_b.png").exists()


def test_json_safe_flags_every_non_finite_number():
    from orchestrator.store.files import json_dumps, restore_nonfinite

    text = json_dumps({"a": float("inf"), "b": [1.0, float("nan")], "c": {"d": -np.inf}, "e": 1})
    d = json.loads(text, parse_constant=lambda c: pytest.fail(c))
    assert d["a"] is None and d["nonfinite"] == {"a": "inf", "b[1]": "nan", "c.d": "-inf"}
    assert restore_nonfinite(d)["a"] == float("inf") and "nonfinite" not in d


def test_unknown_record_entries_reported_in_the_first_pass(tmp_path, fmu_dir, capsys):
    text = open(CLOSED).read().replace('compare_with = "open_loop_step.toml"', "")
    text = text.replace("step_size = 0.01", "step_size = -0.01")                 # a structural problem
    text = text.replace('record = ["object.q_1",', 'record = ["object.no_such_output", "object.q_1",')
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert main(["run", str(p), "--fmu-dir", fmu_dir, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "simulation.step_size" in err and "unit 'object' has no variable 'no_such_output'" in err, err
