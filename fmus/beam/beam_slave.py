"""Beam.fmu: the discretised Timoshenko beam with free boundary ports (pythonfmu slave).

Inputs ``v_b, w_b`` (velocities imposed at b), ``F_a, T_a`` (force and torque
at a), ``tau_i`` (distributed torques); outputs ``F_b, T_b, v_a, w_a`` and the
collocated torque outputs ``y_i``; energy outputs ``H, E_in, E_diss``. The
clamp v_a = w_a = 0 is left to the master (choose F_a, T_a). Thin wrapper of
:mod:`fmus.beam.model`.
"""
from fmus.beam.model import beam_model, input_gain_vector
from fmus.parameters import PlantParameters, range_problems
from fmus.slave_base import POWER_NOTE, PortHamiltonianSlave

BEAM_PARAMETERS = ("L", "rho", "I_rho", "EI", "K", "tau_kv")


class BeamBase(PortHamiltonianSlave):
    """Shared variables of Beam and BeamClamped."""

    clamped = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        p = self.add_plant_parameters(BEAM_PARAMETERS)
        self.add_integer_parameter("N", "number of beam elements (4N states); range >= 1", p.N, min=1)
        for i, (a, b) in enumerate(p.actuators, start=1):
            self.add_real(f"act_{i}_a", "parameter", f"start of torque actuator interval {i} [m]; range "
                                                     f"0 <= act_{i}_a < act_{i}_b", "m", a, min=0.0)
            self.add_real(f"act_{i}_b", "parameter", f"end of torque actuator interval {i} [m]; range "
                                                     f"act_{i}_a < act_{i}_b <= L", "m", b)
        self.add_real("w_tip_0", "parameter", "initial tip displacement: the beam starts at rest in the static "
                                              "cantilever shape with this tip displacement [m]; "
                                              "range: any finite value", "m", 0.0)
        self.add_real("phi_tip_0", "parameter", "initial tip rotation of that static shape [rad]; "
                                                "range: any finite value", "rad", 0.0)
        self.n_torques = len(p.actuators)
        pw_b = f"power into the beam at b is F_b*v_b + T_b*w_b ({POWER_NOTE})"
        pw_a = f"power into the beam at a is -(F_a*v_a + T_a*w_a) ({POWER_NOTE})"
        self.add_real("v_b", "input", f"transverse velocity imposed at side b (z = L) [m/s]; {pw_b}", "m/s")
        self.add_real("w_b", "input", f"angular velocity imposed at side b [rad/s]; {pw_b}", "rad/s")
        if not self.clamped:
            self.add_real("F_a", "input", f"force applied at side a (z = 0); the clamp reaction when the master "
                                          f"holds v_a = 0 [N]; {pw_a}", "N")
            self.add_real("T_a", "input", f"torque applied at side a [N.m]; {pw_a}", "N.m")
        for i in range(1, self.n_torques + 1):
            self.add_real(f"tau_{i}", "input", f"distributed torque (torque per unit length) on actuator interval {i} "
                                               f"[N.m/m]; power into the beam is tau_{i}*y_{i} ({POWER_NOTE})", "N.m/m")
        self.add_real("F_b", "output", f"shear force at side b, collocated with v_b [N]; {pw_b}", "N")
        self.add_real("T_b", "output", f"bending moment at side b, collocated with w_b [N.m]; {pw_b}", "N.m")
        if not self.clamped:
            self.add_real("v_a", "output", f"transverse velocity at side a [m/s]; {pw_a}", "m/s")
            self.add_real("w_a", "output", f"angular velocity at side a [rad/s]; {pw_a}", "rad/s")
        for i in range(1, self.n_torques + 1):
            self.add_real(f"y_{i}", "output", f"collocated output of torque port {i}: integral of the angular "
                                              f"velocity over interval {i} [m.rad/s]; power into the beam is "
                                              f"tau_{i}*y_{i} ({POWER_NOTE})", "m.rad/s")
        if self.clamped:
            self.add_real("F_a", "output", "clamp reaction force at side a (Lagrange multiplier, constant over the "
                                           f"last step) [N]; it does no work since v_a = 0 ({POWER_NOTE})", "N")
            self.add_real("T_a", "output", "clamp reaction torque at side a (Lagrange multiplier) [N.m]; it does no "
                                           f"work since w_a = 0 ({POWER_NOTE})", "N.m")
        self.add_energy_outputs()
        self.add_real("E_ext", "output", "energy supplied inside the unit, not through its ports: the actuator gain "
                                         "error, sum of h*(g_i - 1)*tau_i*y_mid_i, so that H - H(0) = E_in + E_ext - "
                                         f"E_diss [J] ({POWER_NOTE})", "J")
        # registered last: the value references of the other variables are those of builds without gains
        #: actuator-gain parameter -> the input it scales (read by the native generator)
        self.gain_inputs = {}
        for i in range(1, self.n_torques + 1):
            self.add_real(f"g_{i}", "parameter", f"actuator gain of torque port {i}: the torque applied to the beam is "
                                                 f"g_{i}*tau_{i} while the port power stays tau_{i}*y_{i}, the "
                                                 f"difference is booked in E_ext; 1: the nominal actuator; range: any "
                                                 "finite value", "1", 1.0)
            self.gain_inputs[f"g_{i}"] = f"tau_{i}"

    def input_gains(self, system):
        return input_gain_vector(system.input_names, [getattr(self, f"g_{i}") for i in range(1, self.n_torques + 1)])

    def current_parameters(self) -> PlantParameters:
        acts = tuple((getattr(self, f"act_{i}_a"), getattr(self, f"act_{i}_b")) for i in range(1, self.n_torques + 1))
        values = {n: getattr(self, n) for n in BEAM_PARAMETERS}
        problems = range_problems(values, self.N, acts)
        if problems:
            raise ValueError("; ".join(problems))
        return self.built.with_updates(N=int(self.N), actuators=acts, **values)

    def parameter_problems(self):
        out = super().parameter_problems()
        acts = tuple((getattr(self, f"act_{i}_a"), getattr(self, f"act_{i}_b")) for i in range(1, self.n_torques + 1))
        return out + range_problems({n: getattr(self, n) for n in BEAM_PARAMETERS}, self.N, acts)

    def initial_state(self, system):
        return self.model.deflected_state(self.w_tip_0, self.phi_tip_0)


class Beam(BeamBase):
    """Timoshenko beam, free boundary ports (the master enforces the clamp)."""

    model_identifier = "TimoshenkoBeam"
    description = "Timoshenko beam (structure-preserving pH discretisation), boundary ports free"

    def make_system(self):
        self.model = beam_model(self.current_parameters())
        return self.model.system

    def read_outputs(self, x, step_result=None):
        y = self._stepper.output(x)
        self.F_b, self.T_b = y[0], y[1]
        self.v_a, self.w_a = -y[2], -y[3]
        for i in range(self.n_torques):
            setattr(self, f"y_{i + 1}", y[4 + i])
