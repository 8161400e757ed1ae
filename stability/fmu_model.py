"""The FMU's Model Exchange interface as f(x, u) and outputs(x, u) (:class:`FMUModel`)."""
from __future__ import annotations

import numpy as np

from fmu_plant import Plant, ensure_fmu

from .common import FMU_STATES, MEAS_NAMES, PLANT_INPUTS

# ------------------------------------------------------------------------------------------
# the FMU (Model Exchange) as a function of (state, input)

class FMUModel:
    """The FMU's Model Exchange interface as f(x, u) and outputs(x, u) for linearisation.

    Parameters
    ----------
    params : dict
        FMU parameters (e.g. ``Scenario.plant_params``).
    fmu_path : path, optional
        Helicopter.fmu (FMI 2.0) or Helicopter3.fmu (FMI 3.0); default ``fmu_plant.ensure_fmu()``.

    Use as a context manager (it owns an FMU instance).  States in :data:`FMU_STATES` order,
    inputs in :data:`PLANT_INPUTS` order.
    """

    def __init__(self, params: dict, fmu_path=None):
        self.params = dict(params)
        self._plant = Plant(fmu_path or ensure_fmu(), self.params, interface="me",
                            instance_name="stability")

    def __enter__(self) -> "FMUModel":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the FMU instance."""
        self._plant.close()

    def set(self, x, u) -> None:
        """Set the continuous state x (13,) and the inputs u (4,)."""
        self._plant.set_continuous_states(np.asarray(x, float))
        self._plant.set_inputs(*[float(v) for v in u])

    def derivatives(self, x, u) -> np.ndarray:
        """f(x, u), shape (13,), from fmi2GetDerivatives / fmi3GetContinuousStateDerivatives."""
        self.set(x, u)
        return self._plant.derivatives()

    def outputs(self, x, u) -> np.ndarray:
        """The measurement (14,) of :data:`MEAS_NAMES` at (x, u)."""
        self.set(x, u)
        y = self._plant.outputs()
        return np.array([y[n] for n in MEAS_NAMES])

    def jacobians(self, x, u):
        """(A13, B13, C13, D13) at (x, u) from fmi2GetDirectionalDerivative (FMI 3.0:
        fmi3GetDirectionalDerivative).

        Shapes (13, 13), (13, 4), (14, 13), (14, 4): d der(x) / d(x, u) and d meas / d(x, u).
        The FMU differentiates by central differences with the step cbrt(eps) max(1, |x_j|)
        (fmi_common.c, shared by both FMUs), i.e. a relative error ~1e-10 on these smooth functions.
        """
        self.set(x, u)
        p = self._plant
        der = [f"der({s})" for s in FMU_STATES]
        A = p.jacobian(der, FMU_STATES)
        B = p.jacobian(der, PLANT_INPUTS)
        C = p.jacobian(MEAS_NAMES, FMU_STATES)
        D = p.jacobian(MEAS_NAMES, PLANT_INPUTS)
        return A, B, C, D
