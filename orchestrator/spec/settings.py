"""The run settings a user writes in ``[simulation]``: the energy watchdog, step control and the twin scenario.
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass

from orchestrator.spec.toml import ScenarioError

#: Watchdog policies: stop the run, warn once, or no check.
WATCHDOG_POLICIES = ("stop", "warn", "off")
#: Default tolerance on the energy created by the coupling, relative to the system's energy scale.
DEFAULT_ENERGY_TOLERANCE = 0.1
#: Default absolute floor of that tolerance in J (matters only while the energy scale is still ~0).
DEFAULT_ENERGY_FLOOR = 1e-12
#: A ``stop`` policy ends the run when the violation exceeds this multiple of the tolerance.
DEFAULT_STOP_FACTOR = 10.0


@dataclass
class WatchdogSettings:
    """Energy watchdog configuration (``[simulation]`` keys ``watchdog``, ``energy_tolerance``, ``energy_floor``).

    Attributes
    ----------
    policy : {'stop', 'warn', 'off'} or None
        None: ``stop`` for the explicit algorithms (and with delayed direct bonds), ``warn`` for the
        implicit one.
    tolerance : float
        Allowed energy created by the coupling (per bond and in total), relative to
        the energy scale of the system (> 0).
    floor : float
        Absolute floor of the allowed energy in J (>= 0).
    stop_factor : float
        ``stop`` ends the run when the created energy exceeds ``stop_factor`` times the allowed one (>= 1).
    """

    policy: str | None = None
    tolerance: float = DEFAULT_ENERGY_TOLERANCE
    floor: float = DEFAULT_ENERGY_FLOOR
    stop_factor: float = DEFAULT_STOP_FACTOR

    def resolved(self, algorithm: str, delayed: bool = False) -> "WatchdogSettings":
        """The policy for a run: None becomes ``stop`` for the explicit algorithms and for a run with delayed
        direct bonds (whose channels create energy whatever the algorithm), ``warn`` otherwise."""
        policy = self.policy or ("warn" if algorithm == "implicit" and not delayed else "stop")
        return WatchdogSettings(policy, self.tolerance, self.floor, self.stop_factor)


def watchdog_settings(policy=None, tolerance=None, floor=None, stop_factor=None, where="simulation"):
    """Validated :class:`WatchdogSettings`; raises ValueError listing every bad value (names the key)."""
    problems = []
    if policy is not None and policy not in WATCHDOG_POLICIES:
        problems.append(f"{where}.watchdog must be one of {', '.join(WATCHDOG_POLICIES)}; got {policy!r}")

    def num(name, v, default, lo, strict):
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or \
                (float(v) <= lo if strict else float(v) < lo):
            problems.append(f"{where}.{name} must be a finite number {'>' if strict else '>='} {lo:g}; got {v!r}")
            return default
        return float(v)

    s = WatchdogSettings(policy, num("energy_tolerance", tolerance, DEFAULT_ENERGY_TOLERANCE, 0.0, True),
                         num("energy_floor", floor, DEFAULT_ENERGY_FLOOR, 0.0, False),
                         num("energy_stop_factor", stop_factor, DEFAULT_STOP_FACTOR, 1.0, False))
    if problems:
        raise ValueError("\n".join(problems))
    return s


STEP_CONTROLS = ("fixed", "energy")


@dataclass
class StepControlSettings:
    """``[simulation]`` keys ``step_control``, ``step_tolerance``, ``step_abs_tolerance``, ``min_step``, ``max_step``.

    ``tolerance`` is the relative tolerance; ``abs_tolerance`` (J per step) defaults
    to 1e-15 J, i.e. only the relative criterion acts. ``min_step`` / ``max_step``
    default to the step size / 1000 and 2 x the step size.
    """

    mode: str = "fixed"
    tolerance: float = 1e-2
    abs_tolerance: float | None = None
    min_step: float | None = None
    max_step: float | None = None
    safety: float = 0.8
    kP: float = 0.2
    kI: float = 0.15
    min_change: float = 0.2
    max_change: float = 1.2
    envelope: float = 1.0
    reject: bool = True
    first_step: float | None = None


def step_control_settings(mode=None, tolerance=None, abs_tolerance=None, min_step=None, max_step=None,
                          where="simulation") -> StepControlSettings:
    """Validated settings; raises ValueError naming every bad key and its allowed range."""
    problems = []
    if mode is not None and mode not in STEP_CONTROLS:
        problems.append(f"{where}.step_control must be one of {', '.join(STEP_CONTROLS)}; got {mode!r}")

    def num(name, v):
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or float(v) <= 0:
            problems.append(f"{where}.{name} must be a finite number > 0; got {v!r}")
            return None
        return float(v)

    s = StepControlSettings(mode or "fixed", num("step_tolerance", tolerance) or 1e-2,
                            num("step_abs_tolerance", abs_tolerance), num("min_step", min_step), num("max_step", max_step))
    if s.min_step is not None and s.max_step is not None and s.min_step > s.max_step:
        problems.append(f"{where}.min_step must be <= {where}.max_step; got {s.min_step:g} > {s.max_step:g}")
    if problems:
        raise ValueError("\n".join(problems))
    return s


def _resolve(path: str, value: str) -> str:
    return os.path.join(os.path.dirname(os.path.abspath(path)), value)


def compare_with_problems(path: str, value) -> list:
    """Problems of the value of ``[simulation] compare_with`` in scenario ``path`` (empty list: fine or absent).

    The value names another scenario file, relative to ``path``, that ``run`` executes too. Only its
    form is checked here (parsing a scenario must not depend on the files beside it: a sweep parses
    copies elsewhere); :func:`twin_path` checks that the file exists before ``run`` starts.
    """
    if value is None:
        return []
    if not isinstance(value, str) or not value.endswith(".toml") or os.path.isabs(value):
        return [f"must be the file name of another scenario (relative to this file, ending in .toml); got {value!r}"]
    if os.path.normpath(_resolve(path, value)) == os.path.normpath(os.path.abspath(path)):
        return ["must name another scenario, not this file"]
    return []


def twin_path(spec) -> str | None:
    """Absolute path of the scenario's twin (``[simulation] compare_with``), or None.

    Read from the scenario file, whose form :func:`compare_with_problems` checked when it was loaded.

    Raises
    ------
    ScenarioError
        The twin file does not exist (named with the key and the path looked at).
    """

    try:
        with open(spec.path, "rb") as f:
            value = tomllib.load(f).get("simulation", {}).get("compare_with")
    except (OSError, tomllib.TOMLDecodeError):
        return None
    if value is None:
        return None

    problems = compare_with_problems(spec.path, value)
    if problems:
        raise ScenarioError(spec.path, [f"simulation.compare_with: {problems[0]}"])
    twin = _resolve(spec.path, value)
    if not os.path.isfile(twin):
        raise ScenarioError(spec.path, [f"simulation.compare_with: the twin scenario {twin} does not exist (the "
                                        "file name is relative to the scenario file)"])
    return twin
