"""Per-sample metrics of a sweep: the stability verdict of a record, the exact monolithic reference,
the co-simulation's metrics and the sampled prediction of the co-simulated loop (its bonds and settings)."""
from __future__ import annotations

import math
import os
import re

import numpy as np

from fmus.controller.design import closed_loop
from fmus.metrics import comparison_metrics, response_metrics
from fmus.ph import ExactStepper
from fmus.plant import assemble_plant
from orchestrator.engine.loop_prediction import loop_response, matched_impedance
from orchestrator.engine.observers import WatchdogStop
from orchestrator.spec.scenario import delay_steps

#: the object outputs watched for the stability verdict
OBJECT_OUTPUTS = ("q_2", "q_1", "v", "w")

#: |ln(a4 / a3)| below this (3 % change of the deviation over the last quarter): the record cannot decide
MARGINAL = 0.03
#: a co-simulated check of a sampled prediction counts when |growth| x (record / 4) reaches this: slower
#: modes change the amplitude by less over a quarter of the record than the faster transients do
DECISIVE = 0.1


def stability_verdict(t, columns) -> tuple:
    r"""Decide stability from a record: ``(stable, growth_rate)``.

    ``columns``: list of 1-D arrays on the grid ``t``. With :math:`a_3, a_4` the
    largest deviation from the fourth-quarter mean over the third and fourth
    quarters (worst column), stable iff :math:`a_4 < a_3` or the deviation is
    below :math:`10^{-6}` of the column's peak; growth rate
    :math:`\ln(a_4 / a_3) / (T/4)`. ``stable`` is None (undecided) when no
    column grows clearly but one changes by less than :data:`MARGINAL`
    (:math:`|\ln(a_4/a_3)|`): a nearly undamped mode the record is too short to judge.
    """
    t = np.asarray(t, dtype=float)
    T0, T = t[0], t[-1]
    q3 = (t >= T0 + 0.5 * (T - T0)) & (t < T0 + 0.75 * (T - T0))
    q4 = t >= T0 + 0.75 * (T - T0)
    if q3.sum() < 2 or q4.sum() < 2:
        raise ValueError("the record is too short for a stability verdict (needs 8 samples or more)")
    stable, worst, marginal = True, -math.inf, False
    for y in columns:
        y = np.asarray(y, dtype=float)
        if not np.all(np.isfinite(y)):
            return False, math.inf
        y_inf = float(np.mean(y[q4]))
        a3 = float(np.max(np.abs(y[q3] - y_inf)))
        a4 = float(np.max(np.abs(y[q4] - y_inf)))
        peak = float(np.max(np.abs(y)))
        if a4 <= 1e-6 * peak or a4 == 0.0:
            continue
        change = math.log(a4 / a3) if a3 > 0 else math.inf
        worst = max(worst, change / (0.25 * (T - T0)))
        if abs(change) < MARGINAL:
            marginal = True
        elif change > 0:
            stable = False
    if stable and marginal:
        return None, worst  # too little change over the record to call (a nearly undamped mode)
    return stable, (worst if worst > -math.inf else None)


def _roles(spec) -> dict:
    out = {}
    for name, u in spec.units.items():
        out.setdefault(os.path.splitext(os.path.basename(u.fmu))[0], name)
    return out


def _initial_state(plant, spec, beam, obj):
    bp = spec.units[beam].parameters
    op = spec.units[obj].parameters
    x0 = plant.initial_state(float(bp.get("w_tip_0", 0.0)), float(bp.get("phi_tip_0", 0.0)))
    for i, name in enumerate(("q_1_0", "q_2_0", "p_1_0", "p_2_0")):
        x0[plant.n_beam + i] = float(op.get(name, 0.0))
    return x0


def monolithic(spec, params, controller, stop: float, h: float) -> dict:
    """Exact monolithic response of the scenario's plant ``params`` (open loop if ``controller`` is None).

    The plant on the eliminated level (clamp multipliers eliminated), closed
    with ``controller`` by :func:`fmus.controller.design.closed_loop`, stepped
    by :class:`fmus.ph.ExactStepper` with the scenario's sources on the beam
    torques held over each step (the co-simulation's convention), from the
    scenario's initial state, on the co-simulation's grid -- what
    :func:`fmus.reference.simulate` computes, keeping only the object outputs.
    Returns ``time``, ``q_2`` (theta_b), ``q_1``, ``v``, ``w``.
    """

    roles = _roles(spec)
    beam = roles.get("Beam") or roles.get("BeamClamped")
    obj = roles["Object"]
    plant = assemble_plant(params)
    psys = plant.level("eliminated")
    m = psys.ninputs
    steps = int(round(stop / h))
    t = np.arange(steps + 1) * h
    U = np.zeros((steps + 1, m))
    for s in spec.sources:
        if s.input.unit == beam and s.input.var.startswith("tau_"):
            U[:, int(s.input.var[4:]) - 1] += s.values(t)
    sys = psys if controller is None else closed_loop(psys, controller)
    nz = psys.nstates
    x = np.concatenate([plant.from_physical(_initial_state(plant, spec, beam, obj), "eliminated"),
                        np.zeros(sys.nstates - nz)])
    Phi, Gam = ExactStepper(sys).matrices(float(h))
    rows = plant.output_rows("constrained", ("theta_b", "q_b", "v_b", "w_b")) @ plant.to_physical("eliminated")
    Y = np.empty((steps + 1, rows.shape[0]))      # only the outputs are kept (memory O(steps x 4))
    Y[0] = rows @ x[:nz]
    for k in range(steps):
        x = Phi @ x + Gam @ U[k]
        Y[k + 1] = rows @ x[:nz]
    return {"time": t, "q_2": Y[:, 0], "q_1": Y[:, 1], "v": Y[:, 2], "w": Y[:, 3]}


def closed_loop_max_real(params, controller) -> float:
    """Largest real part of the closed-loop eigenvalues: true plant (design level) with the controller."""

    cl = closed_loop(assemble_plant(params).restricted, controller)
    return float(np.linalg.eigvals(cl.A).real.max())


def _step_metrics(t, theta, open_theta) -> dict:
    r = response_metrics(t, theta)
    out = {"theta_b_peak": r["peak"], "theta_b_peak_time": r["peak_time"], "theta_b_final": r["final"],
           "settling_2": r["settling_2"], "settling_5": r["settling_5"]}
    if open_theta is not None:
        c = comparison_metrics(t, open_theta, theta)
        out.update(tail_ratio=c["tail_ratio"], deviation_ratio=c["deviation_ratio"])
    return out


def cosim_metrics(cols: dict, energy: dict, obj: str, twin: dict, failure=None) -> dict:
    """Metrics of one co-simulation from its results.csv columns and energy.json (see the package docstring).

    ``obj``: the object unit's name; ``twin``: the open-loop twin (:func:`monolithic`
    without controller) on the same grid; ``failure``: the RunFailed of a run that stopped.
    """
    rec = {"steps": energy.get("steps_done"), "run_wall_s": energy.get("wall_time_s")}
    for k in ("bond_residual_sum", "max_constraint_violation"):
        rec[k] = energy.get(k)
    if "total_residual" in energy:
        rec["energy_residual"] = energy["total_residual"]
        rec["energy_residual_rel"] = energy["total_residual"] / energy["energy_scale"]
    if failure is not None:
        # the run folder is the worker's and is removed: drop the pointer to it from the message
        rec["status"] = "failed"
        rec["error"] = re.sub(r"; results up to that time are in .*\(energy.json says \"complete\": false\)", "",
                              str(failure))
        theta = cols.get(f"{obj}.q_2")
        peak_open = float(np.max(np.abs(twin["q_2"])))
        if isinstance(failure.__cause__, WatchdogStop):   # the coupling created more energy than the system held
            rec["stable_cosim"], rec["growth_rate"] = False, math.inf
            rec["error"] += " (the co-simulation diverged)"
        elif theta is not None and theta.size and (not np.all(np.isfinite(theta))
                                                 or np.max(np.abs(theta)) > 1e3 * peak_open):
            rec["stable_cosim"], rec["growth_rate"] = False, math.inf
            rec["error"] += " (the response diverged before the unit refused)"
        return rec
    t = cols["time"]
    rec.update(_step_metrics(t, cols[f"{obj}.q_2"], twin["q_2"]))
    rec["stable_cosim"], rec["growth_rate"] = stability_verdict(t, [cols[f"{obj}.{v}"] for v in OBJECT_OUTPUTS])
    return rec


def _channel_bonds(spec, sample: dict, controller):
    """(bond, delay, kind, impedance) of the sample's channel bonds; impedance "matched" from the controller."""

    ch = sample.get("channel") or {}
    names = ch.get("bonds") or []
    ctrl = _roles(spec).get("Controller")
    out = []
    for b in spec.bonds:
        if b.name not in names:
            continue
        kind = ch.get("bond_kind", b.kind)
        delay = float(ch.get("delay", b.delay))
        imp = ch.get("impedance", "matched")
        if kind != "wave":
            imp = None
        elif imp == "matched":
            a_is_ctrl = b.a_in.unit == ctrl
            port = b.a_out if a_is_ctrl else b.b_out          # the controller's output u_i
            idx = int(port.var.rsplit("_", 1)[1]) - 1
            imp = matched_impedance(controller, idx, controller_side_is_a=a_is_ctrl)
        else:
            imp = float(imp)
        out.append((b, delay, kind, imp))
    return out


def _prediction_error(spec, sample, params, controller, theta):
    """max |theta_b(co-simulation) - theta_b(recursion of the predicted one-step map)| / max |theta_b|, or None
    when the scenario is not the map's case (references switched on at t = 0 on the torques, from rest)."""

    roles = _roles(spec)
    beam = roles.get("Beam") or roles.get("BeamClamped")
    if any(float(v) != 0.0 for u in spec.units.values() for k, v in u.parameters.items() if k.endswith("_0")):
        return None
    r = np.zeros(3)
    for src in spec.sources:
        if src.input.unit != beam or not src.input.var.startswith("tau_"):
            return None
        if src.kind == "constant" or (src.kind == "step" and src.start <= 0.0):
            r[int(src.input.var[4:]) - 1] += src.value
        else:
            return None
    h = float(sample["simulation"]["step_size"])
    d, kind, imps, gains, sign = _loop_settings(spec, sample)
    plant = assemble_plant(params)
    rows = plant.output_rows("constrained", ("theta_b",)) @ plant.to_physical("eliminated")
    n = len(theta) - 1
    pred = loop_response(plant.level("eliminated"), controller, h, d, n, rows, r, kind, imps, gains, sign)[:, 0]
    theta = np.asarray(theta, dtype=float)
    if not np.all(np.isfinite(theta)):
        return None
    return float(np.abs(theta - pred).max() / max(np.abs(theta).max(), 1e-300))


def _loop_settings(spec, sample):
    """(delay in steps, kind, impedances at the plant side, actuator gains, sign with the plant as side a) of
    the controller's bonds, in the order of the plant's torque inputs; they must share one delay (whole steps),
    one kind and one sign."""

    h = float(sample["simulation"]["step_size"])
    ctrl = _roles(spec).get("Controller")
    chans = []
    for b in spec.bonds:
        if ctrl in (b.a_in.unit, b.b_in.unit):
            plant_in = b.b_in if b.a_in.unit == ctrl else b.a_in           # the torque input tau_i
            chans.append((int(plant_in.var.rsplit("_", 1)[1]), b))
    chans = [b for _, b in sorted(chans, key=lambda c: c[0])]
    delays = {delay_steps(b.delay, h) for b in chans}
    kinds = {b.kind if b.delay > 0 else "direct" for b in chans}
    signs = {b.sign if b.a_in.unit != ctrl else -b.sign for b in chans}   # as seen with the plant as side a
    if len(delays) != 1 or None in delays or len(kinds) != 1 or len(signs) != 1:
        raise ValueError("the sampled prediction needs one delay (a whole number of steps), one kind and one sign "
                         f"on every controller bond; got delays {sorted(b.delay for b in chans)} s, kinds "
                         f"{sorted(kinds)}")
    kind = kinds.pop()
    gains = [float(sample.get("unit", {}).get(f"g_{i}", 1.0)) for i in range(1, len(chans) + 1)]
    imps = [b.impedance if b.a_in.unit != ctrl else 1.0 / b.impedance for b in chans] if kind == "wave" else None
    return delays.pop(), kind, imps, gains, signs.pop()
