"""The sweep's stability verdict from a record, and the scenario text of a sample."""
import math
import os
import tomllib

import numpy as np
import pytest

from orchestrator.commands.sweep import sample_scenario_text, stability_verdict
from orchestrator.spec.sweep import load_sweep

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_verdict_on_decaying_growing_and_settled_records():
    t = np.linspace(0.0, 40.0, 4001)
    decay = 0.5 + np.exp(-0.05 * t) * np.sin(3 * t)
    grow = 0.5 + np.exp(+0.02 * t) * np.sin(3 * t)
    settled = 0.5 + 1e-9 * np.sin(3 * t) * np.exp(-t)
    stable, rate = stability_verdict(t, [decay])
    assert stable and rate == pytest.approx(-0.05, rel=0.05)
    stable, rate = stability_verdict(t, [grow])
    assert not stable and rate == pytest.approx(0.02, rel=0.3)  # an estimate: max over a window
    assert stability_verdict(t, [settled])[0] is True
    undamped = 0.5 + np.exp(-1e-6 * t) * np.sin(3 * t)
    assert stability_verdict(t, [undamped])[0] is None  # 40 s cannot tell a 1e-6 1/s decay
    assert stability_verdict(t, [undamped, grow])[0] is False
    assert stability_verdict(t, [decay, grow])[0] is False  # the worst column decides
    assert stability_verdict(t, [np.where(t > 30, np.nan, decay)]) == (False, math.inf)
    with pytest.raises(ValueError, match="too short"):
        stability_verdict(t[:5], [decay[:5]])


def test_sample_scenario_declares_the_nominal_controller_plant():
    spec = load_sweep(os.path.join(ROOT, "scenarios", "quick_sweep.toml"))
    s = spec.samples[-1]
    data = tomllib.loads(sample_scenario_text(spec, s))
    assert data["build"]["parameters"]["m_o"] == pytest.approx(2.0)
    assert data["build"]["design_parameters"] == spec.nominal.physical()
    assert data["build"]["passivity"] == s.design["passivity"]
    assert data["simulation"]["stop_time"] == 60.0 and len(data["bonds"]) == 5
