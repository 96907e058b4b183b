"""The native runtime as C: warning-free C99, libc/libm only, sanitizer-clean, errors with reasons, no leaks.

The compiler and binutils checks use the system ``cc``, ``nm`` and ``readelf``; bad input and the
instantiate/free cycles run in subprocesses, so that a crash could not take the test runner down.
"""
import json
import os
import re
import shutil
import subprocess
import sys
import zipfile

import pytest

from fmus.packaging.metadata import MODEL_IDENTIFIERS

from fmus.native.generate import fmi_headers_dir

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
NAMES = ["Beam", "BeamClamped", "Object", "Controller"]
CC = os.environ.get("CC", "cc")


def _sources(native_dir, name, dest):
    with zipfile.ZipFile(f"{native_dir}/{name}.fmu") as z:
        for member in z.namelist():
            if member.startswith("sources/"):
                z.extract(member, dest)
    return os.path.join(dest, "sources")


def _compile(args):
    r = subprocess.run([CC, *args], capture_output=True, text=True)
    return r.returncode, r.stderr


@pytest.mark.parametrize("name", NAMES)
def test_sources_compile_warning_free_c99_pedantic(native_dir, tmp_path, name):
    src = _sources(native_dir, name, tmp_path)
    for f in ("ph_unit.c", "unit_data.c"):
        code, err = _compile(["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2", "-c", "-I", src,
                              "-o", str(tmp_path / f"{f}.o"), os.path.join(src, f)])
        assert code == 0 and not err.strip(), err


@pytest.mark.parametrize("name", NAMES)
def test_binary_needs_only_libc_and_libm(native_dir, tmp_path, name):
    if not (shutil.which("nm") and shutil.which("readelf")):
        pytest.skip("binutils (nm, readelf) not installed")
    with zipfile.ZipFile(f"{native_dir}/{name}.fmu") as z:
        so = z.extract(f"binaries/linux64/{MODEL_IDENTIFIERS[name]}.so", tmp_path)
    needed = re.findall(r"\(NEEDED\)\s+Shared library: \[([^\]]+)\]",
                        subprocess.run(["readelf", "-d", so], capture_output=True, text=True).stdout)
    assert set(needed) <= {"libc.so.6", "libm.so.6"}, needed
    undefined = subprocess.run(["nm", "-D", "--undefined-only", so], capture_output=True, text=True).stdout
    for line in undefined.splitlines():
        kind, sym = line.split()[-2:]
        assert kind == "w" or "@GLIBC_" in sym, line  # weak hooks of the C runtime, or libc/libm symbols
    defined = subprocess.run(["nm", "-D", "--defined-only", so], capture_output=True, text=True).stdout
    exported = {line.split()[-1] for line in defined.splitlines() if line.split()[-2] == "T"}
    assert "fmi2DoStep" in exported and all(s.startswith("fmi2") for s in exported), exported


def _driver(native_dir, tmp_path, name, flags):
    src = _sources(native_dir, name, tmp_path)
    exe = str(tmp_path / f"driver_{name}")
    code, err = _compile(["-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", *flags, "-I", src, "-o", exe,
                          os.path.join(HERE, "native_driver.c"), os.path.join(src, "ph_unit.c"),
                          os.path.join(src, "unit_data.c"), "-lm"])
    return exe, code, err


@pytest.fixture(scope="module")
def sanitizer_available(tmp_path_factory):
    d = tmp_path_factory.mktemp("san")
    (d / "t.c").write_text("int main(void) { return 0; }\n")
    code, _ = _compile(["-fsanitize=address,undefined", "-o", str(d / "t"), str(d / "t.c")])
    if code != 0 or subprocess.run([str(d / "t")]).returncode != 0:
        pytest.skip(f"{CC} cannot build AddressSanitizer/UBSan programs here")
    return True


def _check_under_sanitizers(fmu_dir, tmp_path, name, steps):
    """The driver's checks (rollback, serialisation, refused calls, cycles) built with ASan + UBSan: clean."""
    exe, code, err = _driver(fmu_dir, tmp_path, name, ["-O1", "-g", "-fno-omit-frame-pointer",
                                                       "-fsanitize=address,undefined",
                                                       "-fno-sanitize-recover=undefined"])
    assert code == 0, err
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=0", UBSAN_OPTIONS="print_stacktrace=1")
    r = subprocess.run([exe, "check", str(steps)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"ok {name}" in r.stdout
    assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr, r.stderr[-3000:]


@pytest.mark.parametrize("name", NAMES)
def test_runtime_under_address_and_undefined_behaviour_sanitizers(native_dir, tmp_path, sanitizer_available, name):
    _check_under_sanitizers(native_dir, tmp_path, name, 3000)


def test_fused_step_under_address_and_undefined_behaviour_sanitizers(beam100_dir, tmp_path, sanitizer_available):
    """The Beam at N = 100 takes the fused step (no refinement) and the twisted factorisation over long
    recurrences: the same driver checks under the sanitizers."""
    _check_under_sanitizers(beam100_dir, tmp_path, "Beam", 2000)


def test_master_kernel_under_address_and_undefined_behaviour_sanitizers(native_dir, tmp_path, sanitizer_available):
    """The block-stepping kernel (fmus/native/kernel.c) built with ASan + UBSan and loaded into a Python process
    with the sanitizer runtimes preloaded: every algorithm with and without the clamp, an FMU error inside a
    block and the CSV layout pass give the Python path's bytes, and the sanitizers report nothing."""
    libs = []
    for name in ("libasan.so", "libubsan.so"):
        r = subprocess.run([CC, f"-print-file-name={name}"], capture_output=True, text=True)
        path = r.stdout.strip()
        if r.returncode != 0 or not os.path.isabs(path) or not os.path.exists(path):
            pytest.skip(f"{CC} has no shared {name} to preload into Python")
        libs.append(path)
    env = dict(os.environ, LD_PRELOAD=":".join(libs), TIMOSHENKO_PH_CACHE=str(tmp_path / "cache"),
               TIMOSHENKO_PH_KERNEL_CFLAGS="-O1 -g -fno-omit-frame-pointer -fsanitize=address,undefined "
                                           "-fno-sanitize-recover=undefined",
               ASAN_OPTIONS="detect_leaks=0:abort_on_error=0", UBSAN_OPTIONS="print_stacktrace=1",
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, os.path.join(HERE, "probe_kernel.py"), native_dir], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr, r.stderr[-3000:]
    assert list((tmp_path / "cache" / "kernel").glob("kernel-*.so")), "the sanitized kernel was not built"
    res = json.loads([line for line in r.stdout.splitlines() if line.startswith("RESULT ")][-1][7:])
    assert "error" not in res, res
    assert all(res.values()), res


def test_kernel_compiles_warning_free_c99_pedantic(tmp_path):
    from fmus.native.kernel import KERNEL_SOURCE, kernel_flags

    code, err = _compile([*kernel_flags(), "-Werror", "-I", str(fmi_headers_dir()), "-o", str(tmp_path / "k.so"),
                          str(KERNEL_SOURCE)])
    assert code == 0 and not err.strip(), err


def test_driver_runs_optimised(native_dir, tmp_path):
    exe, code, err = _driver(native_dir, tmp_path, "BeamClamped", ["-O2"])
    assert code == 0, err
    r = subprocess.run([exe, "check", "5000"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr


def _probe(native_dir, *args):
    r = subprocess.run([sys.executable, os.path.join(HERE, "probe_native.py"), native_dir, *args],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    line = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):]), r.stdout + r.stderr


@pytest.fixture(scope="module")
def fmpy_errors(native_dir):
    return _probe(native_dir, "fmpy")[0]


@pytest.mark.parametrize("case, fragment", [
    ("nan_input", "fmi2SetReal: tau_1 = nan is not finite; nothing set, state unchanged"),
    ("inf_input", "fmi2SetReal: F_a = inf is not finite"),
    ("zero_step", "communicationStepSize must be a finite number > 0; got 0"),
    ("negative_step", "communicationStepSize must be a finite number > 0; got -0.1"),
    ("nan_step", "communicationStepSize must be a finite number > 0; got nan"),
    ("wrong_time", "expected currentCommunicationPoint = 0.01 but was 0.5"),
    ("wrong_order", "fmi2EnterInitializationMode: Illegal call sequence"),
    ("step_before_init", "fmi2DoStep: Illegal call sequence"),
    ("set_output", "F_b is an output and cannot be set"),
    ("set_parameter_late", "parameter w_tip_0 can only be set before fmi2ExitInitializationMode"),
    ("overflow", "overflows (the state or its energy would not be finite); step refused, state unchanged"),
    ("other_plant_parameter", "parameter EI is a constant of this native build (1); got 2"),
    ("other_N", "parameter N is a constant of this native build (10); got 11"),
    ("nan_parameter", "w_tip_0 = nan is not finite"),
])
def test_bad_input_gives_fmi2Error_with_reason_through_fmpy(fmpy_errors, case, fragment):
    r = fmpy_errors[case]
    assert r["status"] == 3, r  # fmi2Error, carried by fmpy's FMICallException
    assert len(r["messages"]) == 1 and fragment in r["messages"][0], r["messages"]
    assert r["unchanged"]


def test_unit_recovers_after_refused_calls(fmpy_errors):
    assert fmpy_errors["recovers"]["status"] == 0 and not fmpy_errors["recovers"]["unchanged"]
    assert fmpy_errors["same_plant_parameter"]["status"] == 0


def test_bad_input_through_libcosim_fails_the_step_with_the_reason(native_dir):
    res, text = _probe(native_dir, "libcosim")
    assert res["nan_input_step"] is False
    assert res["outputs_after"] == res["outputs_before"]
    # libcosim prints the unit's message at its error log level
    assert "[FMI status=error" in text and "fmi2SetReal: tau_1 = nan is not finite" in text, text[-2000:]
    assert res["overflow_step"] is False
    assert "overflows (the state or its energy would not be finite)" in text, text[-2000:]


def test_instantiate_free_cycles_do_not_grow(native_dir):
    res, _ = _probe(native_dir, "cycles", "10000")
    rss = res["rss_kib"]
    assert rss["10000"] - rss["1000"] <= 256, rss  # kiB; a leak of one instance per cycle would be megabytes


def test_headers_come_from_fmpy():
    assert (fmi_headers_dir() / "fmi2Functions.h").exists()
