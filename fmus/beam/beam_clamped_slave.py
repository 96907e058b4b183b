"""BeamClamped.fmu: the beam with the clamp v_a = w_a = 0 applied inside (pythonfmu slave).

For importers that cannot enforce the clamp (libcosim, SSP): the clamp is the
constraint ``G^T Q x = 0`` of the step (:class:`fmus.ph.MidpointStepper`), and
the reaction force and torque (its multipliers) are outputs. Inputs ``v_b,
w_b, tau_i``; outputs ``F_b, T_b, y_i, F_a, T_a, H, E_in, E_diss``.
"""
import numpy as np

from fmus.beam.beam_slave import BeamBase
from fmus.beam.model import beam_model
from fmus.ph import PHSystem


class BeamClamped(BeamBase):
    """Timoshenko beam clamped at a (constraint inside the unit)."""

    description = "Timoshenko beam clamped at side a (constraint with multipliers inside), ports at b and torques"
    clamped = True
    model_identifier = "TimoshenkoBeamClamped"

    def make_system(self):
        self.model = beam_model(self.current_parameters())
        s = self.model.system
        keep = [0, 1] + list(range(4, s.ninputs))
        return PHSystem(s.J, s.R, s.Q, s.B[:, keep], s.B[:, [2, 3]], input_names=tuple(s.input_names[i] for i in keep),
                        constraint_names=("F_a", "T_a"), sparse=s.sparse)

    def read_outputs(self, x, step_result=None):
        y = self._stepper.output(x)
        self.F_b, self.T_b = y[0], y[1]
        for i in range(self.n_torques):
            setattr(self, f"y_{i + 1}", y[2 + i])
        if step_result is not None:
            lam = step_result.lam
        else:
            u = np.array([getattr(self, n) for n in self._inputs], dtype=float)
            if self._gain is not None:   # the input the dynamics see
                u = self._gain * u
            lam = self._system.multipliers(x, u) if np.all(np.isfinite(u)) else np.zeros(2)
        self.F_a, self.T_a = float(lam[0]), float(lam[1])
