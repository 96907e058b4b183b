"""Sweep files: a base scenario, axes, designs; validation and the table of samples.

A sweep file (TOML, see ``scenarios/quick_sweep.toml``) has::

    name, description
    scenario = "closed_loop_step.toml"   # the base scenario (path relative to the sweep file)
    metric = "cosim" | "eigen"           # how stability is decided (see orchestrator.commands.sweep)
    keep = "none" | "failures" | "all"   # which samples keep their time series
    check_subset = 4                     # metric = "eigen": samples also co-simulated as a check
    channels = ["actuator_1", ...]       # the bonds the delay and bond_kind axes set (default: the controller's)
    impedance = "matched" | b            # wave impedance of those bonds (see orchestrator.commands.sweep)
    [simulation]  stop_time, step_size, algorithm      (override the base scenario's)
    [sampling]    method = "grid" | "monte-carlo" | "latin-hypercube", samples, seed,
                  nominal = true (one more draw: every distribution axis at its nominal value)
    [axes]        NAME = [v, ...] | {values = [...], relative = bool}
                  | {distribution = "uniform" | "log-uniform" | "normal", low, high | mean, std, relative}
    [[designs]]   label, and build settings (order, state_weight, ..., passivity)

Axis names: the physical plant parameters of :data:`fmus.parameters.PARAMETER_INFO`
(they perturb the *true* plant: the beam and object FMUs are built for the
perturbed values while the controller stays designed for the nominal plant of
the base scenario's ``[build]`` table; ``relative = true`` makes the values
multiples of the nominal value), the simulation settings ``algorithm`` and
``step_size``, and exactly the design (build) settings of a scenario's
``[build]`` table: ``order`` and :data:`fmus.packaging.build.DESIGN_DEFAULTS`,
plus ``backend`` (one of :data:`fmus.packaging.build.BACKENDS`).

One validation for a value wherever it comes from: every axis value (and every
``[[designs]]`` setting) goes through the same checks as the scenario key it
overrides (``simulation.step_size`` > 0, ``build.input_weight`` > 0, ...), and
every sample's time grid through the run's own limit (:class:`orchestrator.spec.grid.TimeGrid`
with at most :data:`MAX_SAMPLE_STEPS` steps), before any sample runs. A sweep
of more than :data:`MAX_SAMPLES` samples is refused before its table is formed.

Channel, mesh and unit axes: the channel settings ``delay`` (seconds, a multiple of the step, as
the ``delay`` key of a ``[[bonds]]`` entry) and ``bond_kind`` (``direct`` or
``wave``) of the ``channels`` bonds; ``N``, the mesh of the true plant (the
controller stays designed on the base scenario's mesh); the actuator gains
``g_1``, ``g_2``, ``g_3`` of the beam unit (parameters of the Beam FMU, no
rebuild).

Samples: the list axes and the ``[[designs]]`` entries form a full factorial;
the distribution axes are drawn ``samples`` times (Monte Carlo or Latin
hypercube, seeded) and every draw is combined with every factorial point (the
same random plants for every controller: paired comparisons).

:func:`load_sweep` reports every problem of the file (and of its base
scenario) at once, each with its location, before anything runs.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import tomllib
from dataclasses import dataclass, field

import numpy as np

from fmus.packaging.build import BACKENDS as BUILD_BACKENDS
from fmus.packaging.build import DESIGN_DEFAULTS
from fmus.parameters import PARAMETER_INFO, PlantParameters, range_problems
from orchestrator.spec.grid import GridError, TimeGrid
from orchestrator.spec.scenario import (ALGORITHMS, BOND_KINDS, SystemSpec, _build_problems, delay_problem,
                                        parse_scenario)
from orchestrator.spec.toml import ScenarioError, _number, _Problems, read_toml_text, toml_key_lines, toml_loads

__all__ = ["SweepError", "SweepSpec", "Sample", "load_sweep", "parse_sweep", "design_keys", "METRICS", "KEEP",
           "SAMPLING", "DISTRIBUTIONS"]

METRICS = ("cosim", "eigen")
KEEP = ("none", "failures", "all")
SAMPLING = ("grid", "monte-carlo", "latin-hypercube")
DISTRIBUTIONS = ("uniform", "log-uniform", "normal")
SIM_AXES = ("algorithm", "step_size")
#: The most samples a sweep may have (a larger table is refused at once, before it is formed).
MAX_SAMPLES = 50_000
#: The most macro steps one sample may take (the open-loop twin and the record are held in a worker's memory).
MAX_SAMPLE_STEPS = 10 ** 6
#: axes of the bonds named by the sweep's ``channels`` (orchestrator.engine.channels)
CHANNEL_AXES = ("delay", "bond_kind")
#: the true plant's mesh
MESH_AXES = ("N",)
#: parameters of the beam unit set per sample (no rebuild)
UNIT_AXES = ("g_1", "g_2", "g_3")


class SweepError(ScenarioError):
    """A sweep file has problems; ``problems`` lists each one with its location."""


class _SweepProblems(_Problems):
    """The scenario validator's problem list; a location is a key path or a text to look for."""

    def __init__(self, text: str):
        super().__init__(toml_key_lines(text))
        self.text = text

    def line(self, key):
        if isinstance(key, str):
            for i, line in enumerate(self.text.splitlines(), start=1):
                if key in line:
                    return i
            return None
        return super().line(key)


def _unknown_keys(p, where, table, allowed, what="key"):
    """Every key of ``table`` not in ``allowed`` (its location: the key's own line)."""
    for key in sorted(set(table) - set(allowed)):
        p.add(f"{where}.{key}" if where else key, f"unknown {what}; allowed: {', '.join(allowed)}",
              tuple(where.split(".")) + (key,) if where else (key,))


#: the units' backends a sweep can run (``backend`` at the top of the file, in a design or as a design axis)
BACKENDS = ("native", "pythonfmu")


def default_backend() -> tuple:
    """(backend, reason) of a sweep that does not choose: native units when a C compiler is there (they
    build from the same model and run about ten times faster), else pythonfmu."""

    cc = os.environ.get("CC", "cc")
    if shutil.which(cc):
        return "native", f"default: C compiler {cc} found"
    return "pythonfmu", f"default: no C compiler ({cc}) for the native units"


def design_keys() -> dict:
    """The design (build) settings a sweep may set: name -> default.

    Exactly the settings of a scenario's ``[build]`` table that choose the
    controller and the backend: ``order``, :data:`fmus.packaging.build.DESIGN_DEFAULTS`
    and ``backend`` (no internal argument of the builder such as ``log``).
    """

    return {"order": 4, **DESIGN_DEFAULTS, "backend": BUILD_BACKENDS[0]}


@dataclass
class Axis:
    """One sweep axis: a list of values or a distribution."""

    name: str
    kind: str  # "plant" | "simulation" | "design"
    values: list | None = None
    distribution: str | None = None
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    relative: bool = False

    def draw(self, u: np.ndarray) -> np.ndarray:
        """Map uniform numbers u in (0, 1) to the distribution (inverse CDF)."""
        if self.distribution == "uniform":
            return self.low + (self.high - self.low) * u
        if self.distribution == "log-uniform":
            return np.exp(np.log(self.low) + (np.log(self.high) - np.log(self.low)) * u)
        from scipy.stats import norm  # scipy.stats costs about 1 s to import: only for normal draws
        return self.mean + self.std * norm.ppf(u)


@dataclass
class Sample:
    """One co-simulation of a sweep.

    ``plant`` holds the true-plant values (absolute), ``design`` the complete
    build settings, ``simulation`` stop_time, step_size and algorithm, ``axes``
    the value of every axis as the table shows it (relative axes as factors).
    """

    index: int
    key: str
    axes: dict
    design_label: str
    plant: dict
    design: dict
    simulation: dict
    #: delay and kind of the sweep's channel bonds (empty: the base scenario's bonds)
    channel: dict = field(default_factory=dict)
    #: beam unit parameters (actuator gains)
    unit: dict = field(default_factory=dict)
    #: the true plant's mesh (None: the base scenario's)
    mesh: int | None = None


@dataclass
class SweepSpec:
    name: str
    description: str
    path: str
    scenario: SystemSpec
    scenario_text: str
    nominal: PlantParameters
    axes: list
    designs: list  # (label, settings dict)
    metric: str
    keep: str
    check_subset: int
    method: str
    n_draws: int
    seed: int
    simulation: dict
    samples: list = field(default_factory=list)
    #: the units' backend of samples whose design does not set one ("native" or "pythonfmu")
    backend: str = "pythonfmu"
    #: why: "asked for" (the sweep's ``backend`` key) or the default's reason
    backend_reason: str = ""
    #: bonds the channel axes set, and their wave impedance ("matched" or a number)
    channels: list = field(default_factory=list)
    impedance: object = "matched"
    #: draw 0 holds every distribution axis at its nominal value (plant: nominal, actuator gains: 1)
    nominal_draw: bool = False

    @property
    def digest(self) -> str:
        """Identifies the sweep's content (to refuse resuming a different sweep into one folder)."""
        body = json.dumps({"samples": [s.key for s in self.samples], "metric": self.metric,
                           "scenario": self.scenario_text}, sort_keys=True)
        return hashlib.sha256(body.encode()).hexdigest()[:16]

    def plant_axes(self):
        return [a for a in self.axes if a.kind == "plant"]


def _sample_key(plant, design, simulation, metric, extra=None) -> str:
    body = {"plant": plant, "design": design, "simulation": simulation, "metric": metric}
    if extra:   # channel, unit and mesh settings (absent: the key of a sweep without them is unchanged)
        body["extra"] = extra
    text = json.dumps(body, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _axis(p, name, raw, dkeys, design_defaults):
    where = f"axes.{name}"
    if name in PARAMETER_INFO:
        kind = "plant"
    elif name in SIM_AXES:
        kind = "simulation"
    elif name in CHANNEL_AXES:
        kind = "channel"
    elif name in MESH_AXES:
        kind = "mesh"
    elif name in UNIT_AXES:
        kind = "unit"
    elif name in dkeys:
        kind = "design"
    else:
        p.add(where, "unknown axis; allowed: the plant parameters " + ", ".join(PARAMETER_INFO)
              + "; the simulation settings " + ", ".join(SIM_AXES) + "; the channel settings "
              + ", ".join(CHANNEL_AXES) + "; the true plant's mesh N; the actuator gains " + ", ".join(UNIT_AXES)
              + "; the design settings " + ", ".join(dkeys), f"{name} =")
        return None
    if isinstance(raw, list):
        raw = {"values": raw}
    if not isinstance(raw, dict):
        p.add(where, "must be a list of values or a table {values = [...]} or {distribution = ...}", f"{name} =")
        return None
    allowed = ("values", "relative") if "distribution" not in raw else (
        "distribution", "low", "high", "mean", "std", "relative")
    _unknown_keys(p, where, raw, allowed)
    relative = raw.get("relative", False)
    if not isinstance(relative, bool):
        p.add(f"{where}.relative", f"must be true or false; got {relative!r}", f"{name} =")
        relative = False
    if relative and kind != "plant":
        p.add(f"{where}.relative", "only plant parameters can be relative to the nominal value", f"{name} =")
        relative = False
    ax = Axis(name, kind, relative=relative)
    if "distribution" in raw:
        dist = raw["distribution"]
        if kind not in ("plant", "unit") and name != "step_size" and not isinstance(design_defaults.get(name), float):
            p.add(f"{where}.distribution", "a distribution needs a real-valued axis (a plant parameter, step_size, "
                  "an actuator gain or a real design weight)", f"{name} =")
            return None
        if dist not in DISTRIBUTIONS:
            p.add(f"{where}.distribution", f"must be one of {', '.join(DISTRIBUTIONS)}; got {dist!r}", f"{name} =")
            return None
        ax.distribution = dist
        if dist in ("uniform", "log-uniform"):
            ax.low = _number(p, f"{where}.low", raw.get("low"), f"{name} =")
            ax.high = _number(p, f"{where}.high", raw.get("high"), f"{name} =")
            if name == "step_size" and ax.low is not None and not ax.low > 0:
                p.add(f"{where}.low", f"step_size must be > 0 (as simulation.step_size); got low = {ax.low:g}",
                      f"{name} =")
                return None
            if ax.low is not None and ax.high is not None:
                if not ax.low < ax.high:
                    p.add(where, f"needs low < high; got low = {ax.low:g}, high = {ax.high:g}", f"{name} =")
                    return None
                if dist == "log-uniform" and ax.low <= 0:
                    p.add(f"{where}.low", f"a log-uniform distribution needs low > 0; got {ax.low:g}", f"{name} =")
                    return None
            if None in (ax.low, ax.high):
                return None
        else:
            if name == "step_size":
                p.add(f"{where}.distribution", "step_size must be > 0: a normal distribution can draw values <= 0 "
                      "(use uniform or log-uniform)", f"{name} =")
                return None
            ax.mean = _number(p, f"{where}.mean", raw.get("mean"), f"{name} =")
            ax.std = _number(p, f"{where}.std", raw.get("std"), f"{name} =", positive=True, allow_zero=False)
            if None in (ax.mean, ax.std):
                return None
        return ax
    values = raw.get("values")
    if not isinstance(values, list) or not values:
        p.add(f"{where}.values", "must be a non-empty list", f"{name} =")
        return None
    ok = []
    for i, v in enumerate(values):
        w = f"{where}.values[{i + 1}]"
        if name == "step_size":   # the checks of simulation.step_size
            x = _number(p, w, v, f"{name} =", positive=True, allow_zero=False)
            if x is not None:
                ok.append(x)
        elif kind in ("plant", "unit") or name == "delay":
            x = _number(p, w, v, f"{name} =", positive=name == "delay")
            if x is not None:
                ok.append(x)
        elif name in ("algorithm", "bond_kind"):
            choices = ALGORITHMS if name == "algorithm" else BOND_KINDS
            if v not in choices:
                p.add(w, f"must be one of {', '.join(choices)}; got {v!r}", f"{name} =")
            else:
                ok.append(v)
        elif name == "N":
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                p.add(w, f"must be an integer >= 1 (elements of the true plant's beam); got {v!r}", f"{name} =")
            else:
                ok.append(v)
        else:
            ok.append(v)  # design values are checked with the design entries
    if len(ok) != len(values):
        return None
    if len(set(map(repr, ok))) != len(ok):
        p.add(f"{where}.values", f"lists a value twice: {values}", f"{name} =")
        return None
    ax.values = ok
    return ax


def _check_design(p, where, settings, dkeys, n_states, needle):
    """Design settings checked exactly as the scenario's ``[build]`` keys they override (and order < 4N)."""

    for k, v in settings.items():
        w = f"{where}.{k}" if not where.endswith("]") or "values" not in where else where
        if k not in dkeys:
            p.add(f"{where}.{k}", "unknown design setting; the design settings are: " + ", ".join(dkeys),
                  needle or f"{k} =")
            continue
        q = _Problems({})
        _build_problems(q, {k: v})
        for item in q.items:
            msg = item.split(": ", 1)[1] if ": " in item else item
            p.add(w, msg + f" (as build.{k})", needle or f"{k} =")
        if not q.items and k == "order" and not v < n_states:
            p.add(w, f"must be an integer with 1 <= order < {n_states} (4N); got {v!r}", needle or f"{k} =")


def _unit_roles(spec: SystemSpec):
    roles = {}
    for name, u in spec.units.items():
        stem = os.path.splitext(os.path.basename(u.fmu))[0]
        roles.setdefault(stem, []).append(name)
    return roles


def parse_sweep(path: str, text: str) -> SweepSpec:
    """Parse and validate a sweep file (and its base scenario); raises :class:`SweepError`."""

    try:
        data = toml_loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(path, [f"TOML syntax error: {exc}"]) from None
    p = _SweepProblems(text)
    top = ("name", "description", "scenario", "metric", "keep", "check_subset", "backend", "simulation", "sampling",
           "axes", "designs", "channels", "impedance")
    _unknown_keys(p, "", data, top, "section or key")
    dkeys = design_keys()
    # ---- base scenario
    scen_rel = data.get("scenario")
    scenario = scen_text = None
    if not isinstance(scen_rel, str):
        p.add("scenario", "the base scenario is required: scenario = \"closed_loop_step.toml\"", "scenario")
    else:
        scen_path = os.path.join(os.path.dirname(os.path.abspath(path)), scen_rel)

        try:
            scen_text = read_toml_text(scen_path)
            scenario = parse_scenario(scen_path, scen_text)
        except ScenarioError as exc:
            for item in exc.problems:
                p.add("scenario", f"{scen_rel}: {item}", "scenario")
    nominal = None
    if scenario is not None:
        b = scenario.build
        try:
            nominal = PlantParameters.from_dict(dict(b.get("parameters", {}), N=int(b.get("elements", 10))))
        except (TypeError, ValueError) as exc:
            p.add("scenario", f"{scen_rel}: [build] does not form a valid plant: {exc}", "scenario")
        roles = _unit_roles(scenario)
        if "Controller" not in roles or not ({"Beam", "BeamClamped"} & set(roles)) or "Object" not in roles:
            p.add("scenario", f"{scen_rel}: a sweep needs a closed loop of the suite's units (Beam.fmu or "
                  f"BeamClamped.fmu, Object.fmu, Controller.fmu); got {', '.join(sorted(roles))}", "scenario")
        if b.get("design_parameters") is not None:
            p.add("scenario", f"{scen_rel}: [build.design_parameters] is set by the sweep itself (the nominal plant "
                  "is the base scenario's [build.parameters])", "scenario")
    n_states = 4 * (nominal.N if nominal else 10)
    # ---- options
    metric = data.get("metric", "cosim")
    if metric not in METRICS:
        p.add("metric", f"must be one of {', '.join(METRICS)}; got {metric!r}", "metric")
    keep = data.get("keep", "none")
    if keep not in KEEP:
        p.add("keep", f"must be one of {', '.join(KEEP)}; got {keep!r}", "keep")
    backend, backend_reason = default_backend()
    if "backend" in data:
        if data["backend"] not in BACKENDS:
            p.add("backend", f"must be one of {', '.join(BACKENDS)}; got {data['backend']!r}", "backend")
        else:
            backend, backend_reason = data["backend"], "asked for"
    check_subset = data.get("check_subset", 4)
    if isinstance(check_subset, bool) or not isinstance(check_subset, int) or check_subset < 0:
        p.add("check_subset", f"must be an integer >= 0; got {check_subset!r}", "check_subset")
        check_subset = 0
    sim = data.get("simulation", {})
    if not isinstance(sim, dict):
        p.add("simulation", "must be a table", "[simulation]")
        sim = {}
    _unknown_keys(p, "simulation", sim, ("stop_time", "step_size", "algorithm"))
    simulation = {"stop_time": scenario.stop_time if scenario else 10.0,
                  "step_size": scenario.step_size if scenario else 0.01,
                  "algorithm": scenario.algorithm if scenario else "implicit"}
    for k in ("stop_time", "step_size"):
        if k in sim:
            v = _number(p, f"simulation.{k}", sim[k], f"{k} =", positive=True, allow_zero=False)
            if v is not None:
                simulation[k] = v
    if "algorithm" in sim:
        if sim["algorithm"] not in ALGORITHMS:
            p.add("simulation.algorithm", f"must be one of {', '.join(ALGORITHMS)}; got {sim['algorithm']!r}",
                  "algorithm")
        else:
            simulation["algorithm"] = sim["algorithm"]
    sampling = data.get("sampling", {})
    if not isinstance(sampling, dict):
        p.add("sampling", "must be a table", "[sampling]")
        sampling = {}
    _unknown_keys(p, "sampling", sampling, ("method", "samples", "seed", "nominal"))
    nominal_draw = sampling.get("nominal", False)
    if not isinstance(nominal_draw, bool):
        p.add("sampling.nominal", f"must be true or false; got {nominal_draw!r}", "nominal")
        nominal_draw = False
    method = sampling.get("method", "grid")
    if method not in SAMPLING:
        p.add("sampling.method", f"must be one of {', '.join(SAMPLING)}; got {method!r}", "method")
    n_draws = sampling.get("samples", 1 if method == "grid" else None)
    if method != "grid" and (isinstance(n_draws, bool) or not isinstance(n_draws, int) or n_draws < 1):
        p.add("sampling.samples", f"{method} needs samples = an integer >= 1 (draws of the distribution axes); "
              f"got {n_draws!r}", "samples")
        n_draws = 0
    seed = sampling.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        p.add("sampling.seed", f"must be an integer >= 0; got {seed!r}", "seed")
        seed = 0
    # ---- axes
    raw_axes = data.get("axes", {})
    if not isinstance(raw_axes, dict):
        p.add("axes", "must be a table", "[axes]")
        raw_axes = {}
    axes = [a for a in (_axis(p, n, v, dkeys, dkeys) for n, v in raw_axes.items()) if a is not None]
    dist_axes = [a for a in axes if a.distribution]
    if method == "grid" and dist_axes:
        p.add("sampling.method", "grid sampling needs list axes; "
              f"{', '.join('axes.' + a.name for a in dist_axes)} are distributions (use monte-carlo or "
              "latin-hypercube)", "method")
    if method != "grid" and not dist_axes and n_draws:
        p.add("sampling.method", f"{method} needs at least one distribution axis", "method")
    channels, impedance = _channel_settings(p, data, scenario, axes)
    for a in axes:
        if a.kind == "design" and a.values is not None:
            for i, v in enumerate(a.values):
                _check_design(p, f"axes.{a.name}.values[{i + 1}]", {a.name: v}, dkeys, n_states, f"{a.name} =")
    # ---- designs
    raw_designs = data.get("designs", [])
    designs = []
    if not isinstance(raw_designs, list):
        p.add("designs", "must be an array of tables [[designs]]", "designs")
        raw_designs = []
    base_design = {"backend": backend}
    if scenario is not None:
        for k in ("order", "state_weight", "input_weight", "passivity", "backend"):
            if k in scenario.build and k in dkeys:
                base_design[k] = scenario.build[k]
    for i, d in enumerate(raw_designs):
        where = f"designs[{i + 1}]"
        if not isinstance(d, dict):
            p.add(where, "must be a table")
            continue
        label = d.get("label", f"design{i + 1}")
        if not isinstance(label, str) or not label:
            p.add(f"{where}.label", f"must be a non-empty string; got {label!r}", "label")
            label = f"design{i + 1}"
        settings = {k: v for k, v in d.items() if k != "label"}
        _check_design(p, where, settings, dkeys, n_states, None)
        if any(a.name in settings for a in axes if a.kind == "design"):
            p.add(where, "sets a design key that is also an axis: "
                  + ", ".join(k for k in settings if any(a.name == k for a in axes)), f"label = \"{label}\"")
        designs.append((label, settings))
    labels = [lab for lab, _ in designs]
    for lab in sorted({lab for lab in labels if labels.count(lab) > 1}):
        p.add("designs", f"label {lab!r} is used by more than one design", f"\"{lab}\"")
    if not designs:
        designs = [("nominal", {})]
    # ---- every plant the sweep will build must be valid (all problems now, not when a sample runs)
    spec = SweepSpec(str(data.get("name", os.path.splitext(os.path.basename(path))[0])),
                     str(data.get("description", "")), path, scenario, scen_text or "", nominal, axes, designs,
                     metric, keep, check_subset, method, int(n_draws or 0), seed, simulation,
                     backend=backend, backend_reason=backend_reason, channels=channels,
                     impedance=impedance, nominal_draw=nominal_draw)
    if scenario is not None:
        for a in axes:
            for unit, u in scenario.units.items():
                if a.kind == "plant" and a.name in u.parameters:
                    p.add(f"axes.{a.name}", f"the base scenario overrides {a.name} in [units.{unit}.parameters]; "
                          "a plant axis sets the true plant through the FMUs' build (remove the override)",
                          f"{a.name} =")
    if nominal is None:
        raise SweepError(path, p.items or ["no valid base scenario"])
    if method != "grid" and not n_draws:
        spec.axes = [a for a in axes if not a.distribution]
    count = len(designs) * (spec.n_draws if any(a.distribution for a in spec.axes) else 1)
    for a in spec.axes:
        if a.values is not None:
            count *= len(a.values)
    if count > MAX_SAMPLES:
        p.add("axes", f"the sweep has {count} samples, more than the limit of {MAX_SAMPLES}: split it into several "
              "sweeps or use fewer values or draws", "[axes]")
        raise SweepError(path, p.items)
    spec.samples = _samples(spec, base_design, dkeys)
    _check_samples(p, spec)
    if p.items:
        raise SweepError(path, p.items)
    return spec


def _channel_settings(p, data, scenario, axes):
    """``channels`` (bond names; default: every bond joining the controller unit) and ``impedance``."""
    raw = data.get("channels")
    names = [b.name for b in scenario.bonds] if scenario is not None else []
    if raw is None:
        ctrl = set(_unit_roles(scenario).get("Controller", [])) if scenario is not None else set()
        chans = [b.name for b in scenario.bonds if {b.a_in.unit, b.b_in.unit} & ctrl] if scenario is not None else []
    elif not isinstance(raw, list) or not all(isinstance(x, str) for x in raw) or not raw:
        p.add("channels", f"must be a non-empty list of bond names; got {raw!r}", "channels")
        chans = []
    else:
        chans = list(raw)
        for x in chans:
            if scenario is not None and x not in names:
                p.add("channels", f"bond {x!r} is not a bond of the base scenario ({', '.join(names)})", "channels")
    imp = data.get("impedance", "matched")
    if imp != "matched" and (isinstance(imp, bool) or not isinstance(imp, (int, float)) or not imp > 0
                             or not np.isfinite(imp)):
        p.add("impedance", f"must be \"matched\" or a number > 0 (the wave impedance of the channel bonds); "
              f"got {imp!r}", "impedance")
        imp = "matched"
    if any(a.kind == "channel" for a in axes) and not chans and scenario is not None:
        p.add("channels", "the delay and bond_kind axes need bonds to set (none joins a controller unit; "
              "list them in channels = [...])", "channels")
    return chans, imp if isinstance(imp, str) else float(imp)


def _draws(spec: SweepSpec) -> list:
    """The distribution axes' values: one dict per draw (empty list of axes -> one empty draw)."""
    dist = [a for a in spec.axes if a.distribution]
    if not dist:
        return [{}]
    rng = np.random.default_rng(spec.seed)
    n, d = spec.n_draws, len(dist)
    if spec.method == "latin-hypercube":
        from scipy.stats import qmc  # scipy.stats costs about 1 s to import: only for Latin-hypercube draws
        u = qmc.LatinHypercube(d=d, seed=rng).random(n)
    else:
        u = rng.random((n, d))
    u = np.clip(u, 1e-12, 1 - 1e-12)
    cols = [a.draw(u[:, j]) for j, a in enumerate(dist)]
    draws = [{a.name: float(cols[j][i]) for j, a in enumerate(dist)} for i in range(n)]
    if spec.nominal_draw:
        draws.insert(0, {a.name: (1.0 if a.relative or a.kind == "unit" else float(getattr(spec.nominal, a.name)))
                         for a in dist})
    return draws


def _samples(spec: SweepSpec, base_design: dict, dkeys: dict) -> list:
    list_axes = [a for a in spec.axes if a.values is not None]
    dist_axes = [a for a in spec.axes if a.distribution]
    draws = _draws(spec)
    nominal = spec.nominal.physical()
    out = []
    for (label, dset), combo, draw in itertools.product(spec.designs, itertools.product(
            *[a.values for a in list_axes]), draws):
        shown = {a.name: v for a, v in zip(list_axes, combo)}
        shown.update(draw)
        plant = dict(nominal)
        design = {k: v for k, v in dkeys.items() if v is not None}
        design.update(base_design)
        design.update(dset)
        simulation = dict(spec.simulation)
        channel, unit, mesh = {}, {}, None
        for a in list_axes + dist_axes:
            v = shown[a.name]
            if a.kind == "plant":
                plant[a.name] = float(v) * nominal[a.name] if a.relative else float(v)
            elif a.kind == "design":
                design[a.name] = v
            elif a.kind == "channel":
                channel[a.name] = v
            elif a.kind == "unit":
                unit[a.name] = float(v)
            elif a.kind == "mesh":
                mesh = int(v)
            else:
                simulation[a.name] = v
        if channel and spec.impedance is not None:
            channel["impedance"] = spec.impedance
        extra = {k: v for k, v in (("channel", channel), ("unit", unit), ("mesh", mesh)) if v}
        out.append(Sample(len(out), _sample_key(plant, design, simulation, spec.metric, extra), shown, label, plant,
                          design, simulation, channel, unit, mesh))
    return out


def _check_samples(p, spec: SweepSpec) -> None:
    """Range problems of the drawn/combined values (reported once per axis, with the worst value)."""
    bad, grids = {}, {}
    for s in spec.samples:
        for problem in range_problems(s.plant):
            name = problem.split()[1]
            bad.setdefault(name, (s.index, problem))
        delay = s.channel.get("delay", 0.0)
        if delay:   # the same rule as a [[bonds]] entry's delay key, against the sample's step
            msg = delay_problem("axes", float(delay), float(s.simulation["step_size"]))
            if msg is not None:
                bad.setdefault("delay", (s.index, msg.split(".delay ", 1)[1]))
        if not s.simulation["step_size"] <= s.simulation["stop_time"]:
            bad.setdefault("step_size", (s.index, f"step_size {s.simulation['step_size']:g} exceeds the stop time "
                                                  f"{s.simulation['stop_time']:g}"))
        else:
            grid = (s.simulation["stop_time"], s.simulation["step_size"])
            if grid not in grids:
                grids[grid] = _grid_problem(*grid)
            if grids[grid]:
                bad.setdefault("step_size", (s.index, grids[grid]))
    for name, (i, problem) in bad.items():
        count = sum(1 for s in spec.samples if any(q.split()[1] == name for q in range_problems(s.plant))) \
            if name not in ("step_size", "delay") else None
        p.add(f"axes.{name}" if any(a.name == name for a in spec.axes) else "simulation",
              f"sample {i + 1}: {problem}" + (f" ({count} sample(s) affected)" if count else ""), f"{name} =")
    seen = {}
    for s in spec.samples:
        if s.key in seen:
            p.add("axes", f"samples {seen[s.key] + 1} and {s.index + 1} are identical (an axis repeats a setting "
                  "that another axis or design already fixes)", None)
            break
        seen[s.key] = s.index


def _grid_problem(stop: float, h: float):
    """The run's own time-grid check of a sample (TimeGrid, at most MAX_SAMPLE_STEPS steps), or None."""

    try:
        TimeGrid(stop, h, MAX_SAMPLE_STEPS, limit_option=None)
    except GridError as exc:
        return f"{exc} (a sweep sample may take at most {MAX_SAMPLE_STEPS:.0e} steps)"
    return None


def load_sweep(path: str) -> SweepSpec:
    """Read and validate a sweep file (see :func:`parse_sweep`)."""

    return parse_sweep(path, read_toml_text(path, SweepError))

