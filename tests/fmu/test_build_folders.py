"""Build folders keep their backend, and export-ssp says "verified" only for what was verified (issue 17).

* ``run`` / ``export-ssp --fmu-dir DIR`` with FMUs of the other backend: exit 2, one line naming the
  backend found, the one asked for and ``--rebuild``; every file in DIR untouched;
* a scenario's ``[build] backend`` is never overridden by ``--backend``;
* ``export-ssp`` without ``--verify`` on an order-6 copy and on a 500 s copy of the shipped scenario:
  "not verified"; after ``--verify`` of a (short) copy, a later export of exactly that is "verified",
  and a copy with another stop time is not.
"""
import hashlib
import os
import shutil

import pytest

from orchestrator.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENARIOS = os.path.join(ROOT, "scenarios")


def _hashes(folder):
    out = {}
    for base, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(base, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def _scenario_copy(tmp_path, name, old, new):
    """A copy of a shipped scenario (and the twins it names) with the line starting ``old`` replaced by ``new``."""
    for f in os.listdir(SCENARIOS):
        shutil.copy(os.path.join(SCENARIOS, f), tmp_path / f)
    path = tmp_path / f"{name}.toml"
    lines = path.read_text().splitlines()
    assert sum(ln.startswith(old) for ln in lines) == 1, old
    path.write_text("\n".join(new if ln.startswith(old) else ln for ln in lines) + "\n")
    return str(path)


def _error_lines(capsys):
    err = capsys.readouterr().err
    return [ln for ln in err.splitlines() if ln.startswith("error:")], err


def test_run_refuses_a_folder_of_native_fmus(native_dir, tmp_path, capsys):
    folder = tmp_path / "native"
    shutil.copytree(native_dir, folder)
    before = _hashes(folder)
    code = main(["run", os.path.join(SCENARIOS, "open_loop_step.toml"), "--fmu-dir", str(folder), "--out",
                 str(tmp_path / "out"), "--stop-time", "0.02", "--quiet"])
    lines, err = _error_lines(capsys)
    assert code == 2 and len(lines) == 1, err
    assert "holds native FMUs" in lines[0] and "pythonfmu backend is asked for" in lines[0] and "--rebuild" in lines[0]
    assert _hashes(folder) == before
    assert not (tmp_path / "out").exists()


def test_run_backend_native_refuses_a_folder_of_pythonfmu_fmus(fmu_dir, tmp_path, capsys):
    folder = tmp_path / "py"
    shutil.copytree(fmu_dir, folder)
    before = _hashes(folder)
    code = main(["run", os.path.join(SCENARIOS, "open_loop_step.toml"), "--backend", "native", "--fmu-dir",
                 str(folder), "--out", str(tmp_path / "out"), "--stop-time", "0.02", "--quiet"])
    lines, err = _error_lines(capsys)
    assert code == 2 and len(lines) == 1, err
    assert "holds pythonfmu FMUs" in lines[0] and "native backend is asked for" in lines[0] and "--rebuild" in lines[0]
    assert _hashes(folder) == before


def test_export_ssp_refuses_a_folder_of_native_fmus(native_dir, tmp_path, capsys):
    folder = tmp_path / "native"
    shutil.copytree(native_dir, folder)
    before = _hashes(folder)
    code = main(["export-ssp", os.path.join(SCENARIOS, "closed_loop_step.toml"), "--fmu-dir", str(folder),
                 "--out", str(tmp_path / "x.ssp")])
    lines, err = _error_lines(capsys)
    assert code == 2 and len(lines) == 1 and "holds native FMUs" in lines[0] and "--rebuild" in lines[0], err
    assert _hashes(folder) == before and not (tmp_path / "x.ssp").exists()


def test_scenario_backend_is_never_overridden(tmp_path, capsys):
    path = tmp_path / "native_scenario.toml"
    text = open(os.path.join(SCENARIOS, "open_loop_step.toml")).read()
    path.write_text(text.replace("[build]", '[build]\nbackend = "native"', 1))
    code = main(["run", str(path), "--backend", "pythonfmu", "--out", str(tmp_path / "out"), "--quiet"])
    lines, err = _error_lines(capsys)
    assert code == 2 and 'build.backend = "native" but --backend pythonfmu' in err and "never overridden" in err, err


def test_build_native_has_its_own_default_folder():
    from fmus.packaging.build import default_fmu_dir
    from orchestrator.cli import build_parser

    args = build_parser().parse_args(["build", "--backend", "native"])
    assert args.out is None and default_fmu_dir("native") == os.path.join("build", "fmus-native")
    assert default_fmu_dir("pythonfmu") == os.path.join("build", "fmus")


@pytest.fixture(scope="module")
def ssp_fmus(fmu_dir, tmp_path_factory):
    """A copy of the default FMUs (a verification record is written beside them)."""
    folder = tmp_path_factory.mktemp("ssp_fmus") / "fmus"
    shutil.copytree(fmu_dir, folder)
    return str(folder)


def _export(capsys, scenario, fmu_dir, out, *extra):
    code = main(["export-ssp", scenario, "--fmu-dir", fmu_dir, "--out", out, *extra])
    return code, capsys.readouterr()


def test_export_ssp_of_an_unverified_copy_says_not_verified(ssp_fmus, tmp_path, capsys):
    long = _scenario_copy(tmp_path, "closed_loop_step", "stop_time = 100.0", "stop_time = 500.0")
    code, cap = _export(capsys, long, ssp_fmus, str(tmp_path / "long.ssp"))
    assert code == 0 and "not verified: run with --verify" in cap.out and "  verified" not in cap.out, cap.out
    (tmp_path / "o6").mkdir()
    order6 = _scenario_copy(tmp_path / "o6", "closed_loop_step", "order = 4", "order = 6")
    code, cap = _export(capsys, order6, str(tmp_path / "fmus6"), str(tmp_path / "o6.ssp"))
    assert code == 0 and "not verified: run with --verify" in cap.out and "  verified" not in cap.out, cap.out


def test_export_ssp_verified_only_for_what_was_verified(ssp_fmus, tmp_path, capsys):
    short = _scenario_copy(tmp_path, "closed_loop_step", "stop_time = 100.0", "stop_time = 0.5")
    code, cap = _export(capsys, short, ssp_fmus, str(tmp_path / "a.ssp"), "--verify")
    assert code == 0 and "  verified: scenario closed_loop_step" in cap.out and "0 .. 0.5 s" in cap.out, cap.out
    code, cap = _export(capsys, short, ssp_fmus, str(tmp_path / "b.ssp"))
    assert code == 0 and "verified by --verify on" in cap.out, cap.out
    code, cap = _export(capsys, short, ssp_fmus, str(tmp_path / "c.ssp"), "--step-size", "0.002")
    assert code == 0 and "not verified: run with --verify" in cap.out, cap.out       # another step
    (tmp_path / "t2").mkdir()
    other = _scenario_copy(tmp_path / "t2", "closed_loop_step", "stop_time = 100.0", "stop_time = 0.6")
    code, cap = _export(capsys, other, ssp_fmus, str(tmp_path / "d.ssp"))
    assert code == 0 and "not verified: run with --verify" in cap.out, cap.out       # another stop time
