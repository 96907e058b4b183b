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
#: Synthesis of the controller: the paper's Q-conjugated LQG (Theorem 1) of the reduced model, the
#: positive-real LQG whose passivity follows from the synthesis (``design.pr_lqg``), or the static
#: collocated rate feedback (:mod:`fmus.controller.baselines`, realised as a pH lag).
SYNTHESES = ("paper", "pr-lqg", "static")
DEFAULT_SYNTHESIS = "paper"
#: Storage scale alpha of ``design.pr_lqg`` (controller storage alpha*Pc, observer gain B Rt^-1 / alpha).
DEFAULT_OBSERVER_SCALE = 0.03
