"""Bad input makes an FMU return an error status with a message naming the variable; the host survives.

Each case runs in a subprocess, so that a crash could not take the test runner down.
"""
import json
import os
import subprocess
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))


def probe(fmu_dir, case):
    r = subprocess.run([sys.executable, os.path.join(HERE, "probe_bad_input.py"), fmu_dir, case],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    line = [l for l in r.stdout.splitlines() if l.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.fixture(scope="module")
def bad(fmu_dir):
    return probe(fmu_dir, "bad-input")


def test_good_step_is_ok(bad):
    assert bad["good_step"]["ok"] and bad["recovers"]["ok"]


@pytest.mark.parametrize("key, fragments", [
    ("nan_input", ["input not finite", "tau_1 = nan", "F_a = inf", "state unchanged"]),
    ("zero_step", ["communication step size must be a finite number > 0; got 0.0"]),
    ("negative_step", ["communication step size must be a finite number > 0; got -0.1"]),
    ("wrong_time", ["expected currentCommunicationPoint = 0.01 but was 0.5"]),
    ("bad_parameter", ["invalid parameters at initialisation", "parameter EI (bending stiffness E*I) must be > 0", "got -1"]),
    ("bad_N", ["elements (N, number of beam elements) must be an integer >= 1; got 0"]),
    ("nan_parameter", ["parameter K = nan is not finite"]),
    ("bad_actuator", ["actuator interval 2 [0.7, 3.0] must satisfy 0 <= a < b <= L = 1"]),
    ("bad_object_parameters", ["parameter m_o (object mass) must be > 0", "parameter r1 (object translational damping) must be >= 0"]),
])
def test_bad_input_gives_error_status_and_message(bad, key, fragments):
    res = bad[key]
    assert not res["ok"]
    assert res["call"] == "fmi2DoStep" and res["status"] in ("discard", "error")
    for f in fragments:
        assert f in res["message"], res["message"]


def test_repeated_instantiate_free_keeps_memory_flat(fmu_dir):
    res = probe(fmu_dir, "instantiate-free")
    growth_mib = (res["rss_kib_after_100"] - res["rss_kib_after_10"]) / 1024
    assert growth_mib < 20, res
