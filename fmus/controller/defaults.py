"""The controller design's defaults and ranges (no numpy: the command line's parser reads them at start-up).

:mod:`fmus.controller.design` uses them; they are defined only here.
"""

#: Weight on the squared angular position at b, theta_b^2 (a physical, mesh-independent quantity).
DEFAULT_THETA_WEIGHT = 100.0
#: Weight on twice the stored energy, x^T Q x (mesh-independent; 0: see docs/design_report.md).
DEFAULT_ENERGY_WEIGHT = 0.0
#: Weight on the Euclidean norm of the design coordinates (depends on the mesh; kept for comparisons).
DEFAULT_STATE_WEIGHT = 0.0
DEFAULT_INPUT_WEIGHT = 0.1
DEFAULT_ORDER = 4
DEFAULT_HORIZON = 100.0
DEFAULT_PASSIVITY = "enforce"
DEFAULT_REDUCTION = "ecm"
DEFAULT_SEED = 0
#: The design's stated performance floor: theta_b tail ratio (closed / open) must not exceed this.
TAIL_RATIO_FLOOR = 0.5
#: Allowed step-response horizons [s] (the figures are sampled every 0.05 s).
HORIZON_RANGE = (1.0, 1.0e4)
