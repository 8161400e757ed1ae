"""The FMI C API as the driver calls it: the function behind each operation per FMI version,
the status names, :class:`FMUError`, and the per-process cache of extracted FMUs."""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

from fmpy import extract

__all__ = ["API", "FMUError", "extract_fmu"]

STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}

# the FMI function behind each operation of the driver, per FMI version (FMUError.function);
# FMI 3.0 has no fmi3SetupExperiment (the start time is an argument of fmi3EnterInitializationMode)
API: dict[int, dict[str, str]] = {
    2: {
        "SetupExperiment": "fmi2SetupExperiment",
        "EnterInitializationMode": "fmi2EnterInitializationMode",
        "ExitInitializationMode": "fmi2ExitInitializationMode",
        "SetReal": "fmi2SetReal",
        "GetReal": "fmi2GetReal",
        "GetBoolean": "fmi2GetBoolean",
        "DoStep": "fmi2DoStep",
        "SetTime": "fmi2SetTime",
        "SetContinuousStates": "fmi2SetContinuousStates",
        "GetContinuousStates": "fmi2GetContinuousStates",
        "GetDerivatives": "fmi2GetDerivatives",
        "GetEventIndicators": "fmi2GetEventIndicators",
        "CompletedIntegratorStep": "fmi2CompletedIntegratorStep",
        "EnterEventMode": "fmi2EnterEventMode",
        "NewDiscreteStates": "fmi2NewDiscreteStates",
        "EnterContinuousTimeMode": "fmi2EnterContinuousTimeMode",
        "GetFMUstate": "fmi2GetFMUstate",
        "SetFMUstate": "fmi2SetFMUstate",
        "FreeFMUstate": "fmi2FreeFMUstate",
        "SerializeFMUstate": "fmi2SerializeFMUstate",
        "DeSerializeFMUstate": "fmi2DeSerializeFMUstate",
        "GetDirectionalDerivative": "fmi2GetDirectionalDerivative",
        "Reset": "fmi2Reset",
        "FreeInstance": "fmi2FreeInstance",
    },
    3: {
        "EnterInitializationMode": "fmi3EnterInitializationMode",
        "ExitInitializationMode": "fmi3ExitInitializationMode",
        "SetReal": "fmi3SetFloat64",
        "GetReal": "fmi3GetFloat64",
        "GetBoolean": "fmi3GetBoolean",
        "DoStep": "fmi3DoStep",
        "SetTime": "fmi3SetTime",
        "SetContinuousStates": "fmi3SetContinuousStates",
        "GetContinuousStates": "fmi3GetContinuousStates",
        "GetDerivatives": "fmi3GetContinuousStateDerivatives",
        "GetEventIndicators": "fmi3GetEventIndicators",
        "CompletedIntegratorStep": "fmi3CompletedIntegratorStep",
        "EnterEventMode": "fmi3EnterEventMode",
        "NewDiscreteStates": "fmi3UpdateDiscreteStates",
        "EnterContinuousTimeMode": "fmi3EnterContinuousTimeMode",
        "GetFMUstate": "fmi3GetFMUState",
        "SetFMUstate": "fmi3SetFMUState",
        "FreeFMUstate": "fmi3FreeFMUState",
        "SerializeFMUstate": "fmi3SerializeFMUState",
        "DeSerializeFMUstate": "fmi3DeserializeFMUState",
        "GetDirectionalDerivative": "fmi3GetDirectionalDerivative",
        "Reset": "fmi3Reset",
        "FreeInstance": "fmi3FreeInstance",
    },
}
class FMUError(Exception):
    """An FMI call returned a status other than OK/Warning (or the driver was misused).

    ``function`` is the FMI function, ``status`` its status code, ``messages`` the log messages
    the FMU emitted during the call (the first of them is part of ``str(err)``).
    """

    def __init__(self, function: str, status: int | None, messages: Sequence[str] = ()):
        self.function = function
        self.status = status
        self.messages = list(messages)
        prefix = function[:4] if function.startswith(("fmi2", "fmi3")) else "fmi2"
        st = prefix + STATUS[status] if status in STATUS else str(status) if status is not None else "error"
        text = "; ".join(self.messages) if self.messages else "(the FMU logged no message)"
        super().__init__(f"{function} -> {st}: {text}")


# ---------------------------------------------------------------------------------------------
# extraction cache: one extracted copy per FMU file version and process (several Plants share
# the same shared library, which is what "no global state in the C code" must make safe)

_extract_lock = threading.Lock()
_extracted: dict[tuple[str, int, int], str] = {}


def _cleanup_extracted() -> None:
    for d in _extracted.values():
        shutil.rmtree(d, ignore_errors=True)
    _extracted.clear()


atexit.register(_cleanup_extracted)


def extract_fmu(fmu_path: Path) -> str:
    """The folder the FMU is extracted to (once per file version and process)."""
    st = fmu_path.stat()
    key = (str(fmu_path), st.st_mtime_ns, st.st_size)
    with _extract_lock:
        d = _extracted.get(key)
        if d is None or not os.path.isdir(d):
            d = extract(str(fmu_path), tempfile.mkdtemp(prefix="helicopter_fmu_"))
            _extracted[key] = d
        return d


# ---------------------------------------------------------------------------------------------
