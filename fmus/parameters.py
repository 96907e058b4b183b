"""Physical parameters of the plant (beam + object) with validation and a fingerprint.

Default values are the normalised units of docs/theory.md#the-model. Every unit of
the suite (FMUs, design, reference) is built from one :class:`PlantParameters`;
its :meth:`~PlantParameters.fingerprint` lets a master refuse units designed for
different plants.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace

#: start, stop, step of the shipped closed-loop scenario (scenarios/closed_loop_step.toml);
#: the builder checks the scenario file against it (fmus.packaging.metadata). Here, not in
#: fmus.slave_base, so that the metadata (read on every run) loads neither pythonfmu nor scipy.
DEFAULT_EXPERIMENT = (0.0, 100.0, 0.01)

__all__ = ["ParameterError", "PlantParameters", "PARAMETER_INFO", "DEFAULT_ACTUATORS"]

#: Default actuator intervals as fractions of L (paper section 4).
DEFAULT_ACTUATORS = ((0.0, 0.1), (0.7, 0.8), (0.9, 1.0))

#: name -> (unit, description, may be zero)
PARAMETER_INFO = {
    "L": ("m", "beam length", False),
    "rho": ("kg/m", "beam mass per unit length", False),
    "I_rho": ("kg.m", "rotational inertia of a cross section per unit length", False),
    "EI": ("N.m2", "bending stiffness E*I", False),
    "K": ("N", "shear stiffness (shear modulus x area x shear coefficient)", False),
    "m_o": ("kg", "object mass", False),
    "m_I": ("kg.m2", "object moment of inertia", False),
    "k1": ("N/m", "object translational spring constant", False),
    "k2": ("N.m/rad", "object rotational spring constant", False),
    "r1": ("N.s/m", "object translational damping", True),
    "r2": ("N.m.s/rad", "object rotational damping", True),
    "tau_kv": ("s", "Kelvin-Voigt retardation time of the beam (strain-rate damping: shear force K*(strain + "
                    "tau_kv*strain rate), moment EI*(curvature + tau_kv*curvature rate); 0: undamped beam)", True),
}


def range_problems(values: dict, N=10, actuators=None) -> list:
    """All range violations of physical ``values`` (name -> value), N and actuator intervals."""
    out = []
    for name, v in values.items():
        unit, desc, zero_ok = PARAMETER_INFO[name]
        try:
            v = float(v)
        except (TypeError, ValueError):
            out.append(f"parameter {name} ({desc}) must be a number; got {v!r}")
            continue
        if not math.isfinite(v):
            out.append(f"parameter {name} ({desc}) must be finite; got {v}")
        elif zero_ok and v < 0:
            out.append(f"parameter {name} ({desc}) must be >= 0 [{unit}]; got {v:g}")
        elif not zero_ok and v <= 0:
            out.append(f"parameter {name} ({desc}) must be > 0 [{unit}]; got {v:g}")
    if isinstance(N, bool) or not isinstance(N, int) or N < 1:
        out.append(f"parameter elements (N, number of beam elements) must be an integer >= 1; got {N!r}")
    if actuators is not None:
        try:
            L = float(values.get("L", 1.0))
            if len(actuators) == 0:
                out.append("at least one actuator interval is required")
            for i, (a, b) in enumerate(actuators, start=1):
                if not (0.0 <= float(a) < float(b) <= L * (1 + 1e-12)):
                    out.append(f"actuator interval {i} [{a}, {b}] must satisfy 0 <= a < b <= L = {L:g}")
        except (TypeError, ValueError):
            out.append(f"actuators must be a list of [a, b] pairs; got {actuators!r}")
    return out


class ParameterError(ValueError):
    """A plant parameter is unknown or outside its allowed range."""


@dataclass(frozen=True)
class PlantParameters:
    """Physical parameters of the clamped Timoshenko beam carrying a mass-spring-damper object.

    Attributes
    ----------
    L, rho, I_rho, EI, K : float
        Beam length [m], mass per length [kg/m], rotational inertia per length
        [kg m], bending stiffness [N m^2], shear stiffness [N]; all > 0.
    m_o, m_I, k1, k2 : float
        Object mass [kg], moment of inertia [kg m^2], translational [N/m] and
        rotational [N m/rad] springs; all > 0.
    r1, r2 : float
        Object translational and rotational damping; >= 0.
    tau_kv : float
        Kelvin-Voigt retardation time of the beam material [s], >= 0 (0: the paper's lossless beam).
    N : int
        Number of beam elements, >= 1.
    actuators : tuple of (float, float)
        Distributed torque intervals [a_i, b_i] in metres, 0 <= a_i < b_i <= L.
        ``None`` means the paper's intervals scaled by L.
    """

    L: float = 1.0
    rho: float = 1.0
    I_rho: float = 1.0
    EI: float = 1.0
    K: float = 1.0
    m_o: float = 1.0
    m_I: float = 1.0
    k1: float = 1.0
    k2: float = 1.0
    r1: float = 0.05
    r2: float = 0.05
    tau_kv: float = 0.0
    N: int = 10
    actuators: tuple = field(default=None)

    def __post_init__(self):
        problems = self.problems()
        if problems:
            raise ParameterError("; ".join(problems))
        acts = self.actuators
        if acts is None:
            acts = tuple((a * self.L, b * self.L) for a, b in DEFAULT_ACTUATORS)
        object.__setattr__(self, "actuators", tuple((float(a), float(b)) for a, b in acts))

    def problems(self) -> list:
        """Every violated range, each naming the parameter and the allowed range."""
        return range_problems({name: getattr(self, name) for name in PARAMETER_INFO}, self.N, self.actuators)

    # ------------------------------------------------------------------ I/O
    @property
    def b(self) -> float:
        """Element width L / N."""
        return self.L / self.N

    def physical(self) -> dict:
        """The physical constants (:data:`PARAMETER_INFO`) as a dict name -> float."""
        return {name: float(getattr(self, name)) for name in PARAMETER_INFO}

    def to_dict(self) -> dict:
        d = self.physical()
        d["N"] = self.N
        d["actuators"] = [list(a) for a in self.actuators]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PlantParameters":
        d = dict(d)
        unknown = sorted(set(d) - set(PARAMETER_INFO) - {"N", "actuators"})
        if unknown:
            raise ParameterError(f"unknown parameter(s) {', '.join(unknown)}; allowed: {', '.join(PARAMETER_INFO)}, N, actuators")
        if "actuators" in d and d["actuators"] is not None:
            d["actuators"] = tuple(tuple(a) for a in d["actuators"])
        return cls(**d)

    def fingerprint(self) -> str:
        """Short SHA-256 of the canonical JSON of all parameters (identifies a plant)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def with_updates(self, **kw) -> "PlantParameters":
        return replace(self, **kw)

    @classmethod
    def from_assignments(cls, assignments, N: int = 10) -> "PlantParameters":
        """Build from ``NAME=VALUE`` strings (the ``--set`` option), reporting all problems at once."""
        values, problems = {}, []
        for item in assignments or ():
            if "=" not in item:
                problems.append(f"--set {item!r}: expected NAME=VALUE")
                continue
            name, _, text = item.partition("=")
            name = name.strip()
            if name not in PARAMETER_INFO:
                problems.append(f"--set {name}: unknown parameter; allowed names: {', '.join(PARAMETER_INFO)}")
                continue
            try:
                values[name] = float(text)
            except ValueError:
                problems.append(f"--set {name}={text}: value must be a number")
        full = {k: getattr(cls, k) for k in PARAMETER_INFO}
        full.update(values)
        problems += range_problems(full, N)
        if problems:
            raise ParameterError("; ".join(problems))
        return cls(N=N, **values)
