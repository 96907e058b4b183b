r"""Manipulated object: mass-spring-damper in translation and rotation (paper eq. 12-16).

States ``[q1, q2, p1, p2]`` (translation, rotation, momenta),

.. math::

    H_o = \tfrac12 (k_1 q_1^2 + k_2 q_2^2 + p_1^2/m_o + p_2^2/m_I),\quad
    J_o = \begin{bmatrix} 0 & I \\ -I & 0 \end{bmatrix},\quad
    R_o = \mathrm{diag}(0, 0, r_1, r_2),\quad B_o = \begin{bmatrix} 0 \\ I \end{bmatrix}

Inputs: force F and torque T applied to the object; outputs: its velocity v and
angular velocity w (power into the object is F v + T w). ``q2`` is the angular
position at b. Only numpy/scipy; no FMI.
"""
from __future__ import annotations

import numpy as np

from ..parameters import PlantParameters
from ..ph import PHSystem

__all__ = ["object_model", "OBJECT_INPUTS", "OBJECT_OUTPUTS", "OBJECT_STATES"]

OBJECT_INPUTS = ("F", "T")
OBJECT_OUTPUTS = ("v", "w")
OBJECT_STATES = ("q_1", "q_2", "p_1", "p_2")


def object_model(params: PlantParameters) -> PHSystem:
    """The object as a 4-state :class:`~fmus.ph.PHSystem` (inputs F, T; outputs v, w)."""
    p = params
    I2 = np.eye(2)
    Z2 = np.zeros((2, 2))
    J = np.block([[Z2, I2], [-I2, Z2]])
    R = np.diag([0.0, 0.0, p.r1, p.r2])
    Q = np.diag([p.k1, p.k2, 1.0 / p.m_o, 1.0 / p.m_I])
    B = np.vstack([Z2, I2])
    return PHSystem(J, R, Q, B, input_names=OBJECT_INPUTS, state_names=OBJECT_STATES, sparse=False)
