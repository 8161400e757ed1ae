"""The helicopter plant (paper eqs. 1-5) as an FMI 2.0 and an FMI 3.0 FMU (each CS + ME), its
build and a driver for either.

>>> from fmu_plant import ensure_fmu, Plant          # doctest: +SKIP
>>> with Plant(ensure_fmu()) as p:                   # doctest: +SKIP
...     p.set_inputs(4.5 * 9.81, 0, 0, 0); p.do_step(0.002); p.outputs()["z"]
>>> with Plant(ensure_fmu(fmi_version=3)) as p:      # doctest: +SKIP  (the cache's Helicopter3.fmu)
...     p.fmi_version
3
"""

from .build import BuildError, build_fmu, ensure_fmu, fmi_version_of, fmu_file_name
from .codegen import variables_markdown
from .driver import FMUError, Plant, PlantState
from .variables import INPUT_NAMES, OUTPUT_NAMES, PARAMETER_DEFAULTS, STATE_NAMES

__all__ = [
    "build_fmu",
    "ensure_fmu",
    "fmu_file_name",
    "fmi_version_of",
    "BuildError",
    "Plant",
    "PlantState",
    "FMUError",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "PARAMETER_DEFAULTS",
    "STATE_NAMES",
    "variables_markdown",
]
