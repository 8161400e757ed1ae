"""Linearised stability checks of the visual-servo loop (python-control), ``helivs stability``.

What it computes (docs/stability.md has the method, the choices and the numbers):

1. The hover equilibrium of a scenario (:func:`find_equilibrium`): level, yaw and height held,
   the feature at the desired pixel y_d, trim inputs from the torque balance; closed form for the
   position, polished by Newton on the FMU and checked by residuals.
2. The plant linearisation from the FMU's Model Exchange interface (:func:`linearize_plant`):
   fmi2GetDirectionalDerivative (or fmi3GetDirectionalDerivative of the FMI 3.0 FMU, the same
   numbers) gives the 13-state Jacobians (quaternion), which are reduced
   *exactly* to a minimal 12-state model through the local chart q = q* (x) exp(delta / 2) of the
   unit quaternion at the equilibrium (delta: body-axis attitude error, rad).  Cross-checked
   against a hand-derived analytic Jacobian of eqs. 1-5 in ZYX Euler coordinates
   (:func:`analytic_plant`); at a level equilibrium the two attitude coordinates coincide to
   first order, so the matrices must agree entry by entry.
3. The controller linearised at the same point with theta-hat frozen at a chosen estimate
   (:func:`linearize_controller`): finite differences of ``Controller.step`` on deep copies, as a
   continuous-time system (the dynamic extension u'' = F(meas, u, u'), evaluated with a zero
   integration interval) and as the discrete map of one control period (two calls of ``step``).
4. The closed loop (:func:`closed_loop`, python-control ``feedback``), its eigenvalues, damping and
   slowest mode, in continuous time and at the scenario period (plant ZOH, ``c2d``).
5. Loop margins with the loop broken at the plant input (:func:`loop_margins`): each channel with
   the others closed (gain/phase/delay margins and SISO disk margins), the multivariable
   return difference min sigma(I + L) and a D-scaled (mu upper bound) multiloop disk margin.
6. The delay margin (:func:`delay_margin`): continuous eigen-loci of L(jw) (uniform delay in all
   four input channels), confirmed with Pade approximants; for the sampled loop the eigen-loci
   of L(exp(jwh)), confirmed by the exact delayed loop at the bracketing whole periods
   (:func:`plant_discrete_delayed` also models fractional delays).
7. The gain margin of the image gain K1 (:func:`k1_gain_margin`): the factor by which K1 may grow
   (and shrink) before an eigenvalue crosses the stability boundary.
8. Plots (:func:`write_plots`) and nonlinear cross-checks in the FMU co-simulation
   (:func:`nonlinear_cross_check`).

All results are returned as python-control objects inside a :class:`StabilityReport`
(:func:`analyse`), so users can continue the analysis.

Conventions: SI units (m, s, rad, N), pixels for the image; NED inertial frame, FRD body frame.
Plant inputs ``u, tau_x, tau_y, tau_z`` (FMU names); the measurement (plant outputs, controller
inputs) is ``x y z vx vy vz phi theta psi p q r img_u img_v``.  The loop transfer L at the plant
input uses the negative-feedback convention L = -K P (closed loop stable iff det(I + L) has no
zeros in the right half plane / outside the unit circle).

Only the torque mode (the paper's chain to the end) is analysed: the rate mode needs a model of
the autopilot's rate loop.  The estimator of eq. 37 is not part of the linear model: theta-hat is
frozen (variant "paper" is analysed as "paper-noadapt" with theta0 = the chosen estimate).

Layout of the package (the names above are re-exported here, ``import stability
as st; st.analyse(...)``):

- ``common``: signal names, :class:`StabilityError`, named StateSpace, attitude geometry;
- ``fmu_model``: :class:`FMUModel`, the FMU's Model Exchange interface as f(x, u);
- ``equilibrium``: :class:`Equilibrium`, :func:`find_equilibrium`;
- ``plant``: :func:`linearize_plant` (chart reduction), :func:`analytic_plant`,
  :func:`compare_plants`;
- ``controller_lin``: :func:`estimate_theta`, :func:`frozen_config`,
  :func:`linearize_controller` (adapter to the controllers' integrated states);
- ``loop``: :func:`closed_loop`, :func:`modes`, :func:`verdict`, the loop at the plant input and
  its frequency response;
- ``margins``: :func:`siso_margins`, :func:`mimo_margins`, :func:`loop_margins`,
  :func:`k1_gain_margin`;
- ``delay``: :func:`delay_margin` and the delay models (Pade, exact sampled delay);
- ``analysis``: :func:`analyse`, :func:`period_sweep`;
- ``report``: :class:`StabilityReport` and its JSON document;
- ``crosscheck``: :func:`nonlinear_cross_check` and the nonlinear runs;
- ``plots``: :func:`write_plots`;
- the command line is ``helivs stability`` (helivs.commands.stability).
"""
from __future__ import annotations

from .analysis import PAPER_NOTES_CONFIGS, analyse, period_sweep
from .common import (
                     FMU_STATES,
                     MEAS_NAMES,
                     PLANT_INPUTS,
                     PLANT_STATES,
                     StabilityError,
                     quaternion_chart,
)

# private helpers that tests/test_stability_linear.py uses
from .controller_lin import (  # noqa: F401
                     ControllerLinearisation,
                     _cmd,
                     _measurement,
                     estimate_theta,
                     frozen_config,
                     linearize_controller,
)
from .crosscheck import (
                     DEFAULT_PERTURBATION,
                     convergence,
                     modal_decay,
                     nonlinear_cross_check,
                     nonlinear_run,
                     predicted_with_delay,
)
from .delay import (
                     _rho_delayed,  # noqa: F401
                     delay_margin,
                     delay_margin_continuous,
                     pade_delay,
                     plant_discrete_delayed,
)
from .equilibrium import Equilibrium, find_equilibrium
from .fmu_model import FMUModel
from .loop import (
                     OSCILLATION_ZETA,
                     closed_loop,
                     default_omega,
                     discretize_plant,
                     freq_response,
                     input_delay_discrete,
                     loop_at_plant_input,
                     loop_channel,
                     modes,
                     spectral_abscissa,
                     verdict,
)
from .margins import k1_gain_margin, loop_margins, mimo_margins, siso_margins
from .plant import analytic_plant, compare_plants, linearize_plant
from .plots import write_plots
from .report import StabilityReport, summary_text

__all__ = ["ControllerLinearisation", "DEFAULT_PERTURBATION", "Equilibrium", "FMUModel",
           "FMU_STATES", "MEAS_NAMES", "OSCILLATION_ZETA", "PAPER_NOTES_CONFIGS", "PLANT_INPUTS",
           "PLANT_STATES", "StabilityError", "StabilityReport", "analyse", "analytic_plant",
           "closed_loop", "compare_plants", "convergence", "default_omega",
           "delay_margin", "delay_margin_continuous", "discretize_plant", "estimate_theta",
           "find_equilibrium", "freq_response", "frozen_config", "input_delay_discrete",
           "k1_gain_margin", "linearize_controller", "linearize_plant", "loop_at_plant_input",
           "loop_channel", "loop_margins", "mimo_margins", "modal_decay", "modes",
           "nonlinear_cross_check", "nonlinear_run", "pade_delay", "period_sweep",
           "plant_discrete_delayed", "predicted_with_delay", "quaternion_chart", "siso_margins",
           "spectral_abscissa", "summary_text", "verdict", "write_plots"]
