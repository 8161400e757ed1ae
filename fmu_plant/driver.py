"""Thin, typed Python driver for the plant FMU over FMPy (docs/INTERFACES.md, section fmu_plant).

Works with either FMU, Helicopter.fmu (FMI 2.0) or Helicopter3.fmu (FMI 3.0, docs/fmi3.md): the
version is read from the modelDescription (``Plant.fmi_version``) and the Python API is the same.
FMPy loads the FMU and drives its life cycle; the hot path (set the 4 inputs, doStep, read all
outputs) calls the raw ``fmi2SetReal`` / ``fmi2DoStep`` / ``fmi2GetReal`` / ``fmi2GetBoolean``
(FMI 3.0: ``fmi3SetFloat64`` / ``fmi3DoStep`` / ``fmi3GetFloat64`` / ``fmi3GetBoolean``) symbols
of the shared library with preallocated ctypes buffers, each call bound once to ctypes objects
of its C parameter types so that ctypes converts nothing per call: several times cheaper than
FMPy's convenience wrappers (they build new ctypes arrays on every call).

Every non-OK status raises :class:`FMUError` carrying the messages the FMU logged during the call.
"""

from __future__ import annotations

import ctypes
import functools
import math
import os
import struct
from collections.abc import Iterable, Mapping, Sequence
from ctypes import POINTER, byref, c_bool, c_double, c_int, c_size_t, c_uint, c_void_p
from pathlib import Path
from types import TracebackType
from typing import Literal

import numpy as np

from .fmi_api import API, FMUError, extract_fmu
from .variables import (
    FEATURE_OUTPUT_NAMES,
    FEATURE_VISIBLE_NAMES,
    INPUT_NAMES,
    MAX_FEATURES,
    OUTPUT_NAMES,
    PARAMETER_DEFAULTS,
    STATE_NAMES,
)

__all__ = ["Plant", "PlantState", "FMUError"]

_STATE_HEADER = struct.Struct("<4sd")  # magic, driver time; then the FMU's own serialized state
_STATE_MAGIC = b"HVP1"


class PlantState:
    """An FMU state (fmi2GetFMUstate / fmi3GetFMUState) owned by one :class:`Plant`; freed with
    it or on ``free()``."""

    __slots__ = ("_plant", "_ptr", "time")

    def __init__(self, plant: "Plant", ptr: c_void_p, time: float):
        self._plant = plant
        self._ptr = ptr
        self.time = time

    def free(self) -> None:
        """Release the FMU's memory for this state now (otherwise at Plant.close())."""
        plant = self._plant
        if self._ptr is not None and self._ptr.value and plant._fmu is not None:
            getattr(plant._fmu, plant._api["FreeFMUstate"])(plant._fmu.component, byref(self._ptr))
        self._ptr = None
        try:
            plant._states.remove(self)
        except ValueError:
            pass


class Plant:
    """The helicopter plant FMU as a context manager.

    >>> with Plant(ensure_fmu()) as p:             # doctest: +SKIP
    ...     p.set_inputs(4.5 * 9.81, 0.0, 0.0, 0.0)
    ...     p.do_step(0.002)
    ...     y = p.outputs()

    ``fmu_path`` is an FMI 2.0 or an FMI 3.0 FMU of the plant (``fmi_version`` tells which).
    ``interface="cs"`` uses Co-Simulation (RK4 inside the FMU, sub-steps <= h_max).
    ``interface="me"`` uses Model Exchange: ``do_step`` then integrates with the same fixed-step
    RK4 (sub-steps <= h_max, quaternion renormalised after each) in Python, handling the
    ``visible`` state events at sub-step ends; ME also offers :meth:`derivatives`,
    :meth:`continuous_states`, :meth:`set_continuous_states` for linearisation, and
    :meth:`jacobian` works for both.
    """

    def __init__(
        self,
        fmu_path: str | os.PathLike[str],
        params: Mapping[str, float] | None = None,
        interface: Literal["cs", "me"] = "cs",
        instance_name: str = "helicopter",
        start_time: float = 0.0,
    ) -> None:
        from fmpy import read_model_description

        if interface not in ("cs", "me"):
            raise ValueError(f"interface must be 'cs' or 'me', not {interface!r}")
        self._fmu = None
        self._states: list[PlantState] = []
        self._log: list[str] = []
        self.interface: str = interface
        self.fmu_path = Path(fmu_path).resolve()
        self.params: dict[str, float] = {}
        for k, v in (params or {}).items():
            if k not in PARAMETER_DEFAULTS:
                raise KeyError(f"unknown parameter {k!r} (see fmu_plant.PARAMETER_DEFAULTS)")
            self.params[k] = float(v)
        self.start_time = float(start_time)
        self._time = self.start_time

        self.model_description = read_model_description(str(self.fmu_path))
        md = self.model_description
        #: 2 or 3, from the modelDescription's fmiVersion
        self.fmi_version: int = 3 if str(md.fmiVersion).startswith("3") else 2
        self._api = API[self.fmi_version]
        self._vars = {v.name: v for v in md.modelVariables}
        self.vr: dict[str, int] = {v.name: v.valueReference for v in md.modelVariables}
        missing = [n for n in (*INPUT_NAMES, *OUTPUT_NAMES) if n not in self.vr]
        if missing:
            raise FMUError("Plant", None, [f"the FMU lacks variables {missing}"])
        unzipdir = extract_fmu(self.fmu_path)

        # logger: keep the messages of the current call
        def _keep(message: bytes | None, unescape: bool) -> None:
            text = message.decode("utf-8", "replace") if message else ""
            self._log.append(text.replace("%%", "%") if unescape else text)
            if len(self._log) > 100:
                del self._log[:50]

        model_id = (md.coSimulation if interface == "cs" else md.modelExchange).modelIdentifier
        kw = dict(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=model_id, instanceName=instance_name)
        if self.fmi_version == 2:
            from fmpy import calloc, free
            from fmpy.fmi2 import (
                FMU2Model,
                FMU2Slave,
                fmi2CallbackAllocateMemoryTYPE,
                fmi2CallbackFreeMemoryTYPE,
                fmi2CallbackFunctions,
                fmi2CallbackLoggerTYPE,
            )

            # FMI 2.0: `message` is a printf format (the FMU escapes '%')
            self._logger_cb = fmi2CallbackLoggerTYPE(lambda env, inst, st, cat, msg: _keep(msg, True))
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.logger = self._logger_cb
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            fmu = (FMU2Slave if interface == "cs" else FMU2Model)(**kw)

            def instantiate() -> None:
                fmu.instantiate(callbacks=self._callbacks)

            inst_name = "fmi2Instantiate"
        else:
            from fmpy.fmi3 import FMU3Model, FMU3Slave

            # FMI 3.0: plain text; FMPy wraps (and keeps alive) the logMessage callback
            def _logger3(env, status, category, message):  # noqa: ANN001, ANN202
                _keep(message, False)

            fmu = (FMU3Slave if interface == "cs" else FMU3Model)(**kw)

            def instantiate() -> None:
                fmu.instantiate(logMessage=_logger3)

            inst_name = "fmi3InstantiateCoSimulation" if interface == "cs" else "fmi3InstantiateModelExchange"
        self._fmu = fmu
        try:
            self._call(inst_name, instantiate)
        except BaseException:
            fmu.freeLibrary()
            self._fmu = None
            raise
        self._setup_raw()
        try:
            self._initialize()
        except BaseException:
            self.close()
            raise

    # --- plumbing ------------------------------------------------------------------------------

    def _call(self, name: str, fn):  # noqa: ANN001, ANN202
        from fmpy.fmi1 import FMICallException

        del self._log[:]
        try:
            res = fn()
        except FMICallException as e:
            raise FMUError(name, e.status, self._log) from None
        except Exception as e:  # e.g. "Failed to instantiate model"
            raise FMUError(name, None, [*self._log, str(e)]) from None
        return res

    def _check(self, name: str, status: int) -> None:
        if status > 1:
            raise FMUError(name, status, self._log)

    def _setup_raw(self) -> None:
        dll = self._fmu.dll
        comp = c_void_p(self._fmu.component)
        self._comp = comp

        def fn(name: str, argtypes: list | None, restype=c_int):  # noqa: ANN001, ANN202
            f = dll[name]  # a fresh function object (FMPy's cached one keeps its own argtypes)
            f.argtypes = argtypes
            f.restype = restype
            return f

        def hot(name: str, *args):  # noqa: ANN202
            """``name`` bound to ``args``, ctypes objects of the C parameter types built here once
            (no argtypes: ctypes converts nothing per call, half the cost of a typed call;
            the arrays and the c_double time / step are refreshed in place by the caller)."""
            return functools.partial(fn(name, None), *args)

        a = self._api
        vrp, dp = POINTER(c_uint), POINTER(c_double)
        if self.fmi_version == 2:
            self._raw_set_real = fn(a["SetReal"], [c_void_p, vrp, c_size_t, dp])
            self._raw_get_real = fn(a["GetReal"], [c_void_p, vrp, c_size_t, dp])
            self._raw_get_bool = fn(a["GetBoolean"], [c_void_p, vrp, c_size_t, POINTER(c_int)])
            bool_t = c_int
        else:
            # FMI 3.0 getters/setters take nValues (= nValueReferences: no arrays); fmi3DoStep
            # returns four flags through pointers (preallocated here)
            set3 = fn(a["SetReal"], [c_void_p, vrp, c_size_t, dp, c_size_t])
            get3 = fn(a["GetReal"], [c_void_p, vrp, c_size_t, dp, c_size_t])
            getb3 = fn(a["GetBoolean"], [c_void_p, vrp, c_size_t, POINTER(c_bool), c_size_t])
            self._raw_set_real = lambda comp, vr, n, buf: set3(comp, vr, n, buf, n)
            self._raw_get_real = lambda comp, vr, n, buf: get3(comp, vr, n, buf, n)
            self._raw_get_bool = lambda comp, vr, n, buf: getb3(comp, vr, n, buf, n)
            bool_t = c_bool
            if self.interface == "cs":     # fmi3DoStep's four output flags, preallocated
                self._step_flags = (c_bool(), c_bool(), c_bool())
                self._last_time = c_double()
        if self.interface == "me":
            self._raw_set_time = fn(a["SetTime"], [c_void_p, c_double])
            self._raw_set_x = fn(a["SetContinuousStates"], [c_void_p, dp, c_size_t])
            self._raw_get_x = fn(a["GetContinuousStates"], [c_void_p, dp, c_size_t])
            self._raw_get_dx = fn(a["GetDerivatives"], [c_void_p, dp, c_size_t])
            self._raw_get_z = fn(a["GetEventIndicators"], [c_void_p, dp, c_size_t])

        self._in_vr = (c_uint * 4)(*(self.vr[n] for n in INPUT_NAMES))
        self._in_buf = (c_double * 4)()
        self._n4 = c_size_t(4)
        real_out = [n for n in OUTPUT_NAMES if self._vars[n].type in ("Real", "Float64")]
        bool_out = [n for n in OUTPUT_NAMES if self._vars[n].type == "Boolean"]
        self._real_out_names = tuple(real_out)
        self._bool_out_names = tuple(bool_out)
        self._out_vr = (c_uint * len(real_out))(*(self.vr[n] for n in real_out))
        self._n_out = c_size_t(len(real_out))
        self._bout_vr = (c_uint * len(bool_out))(*(self.vr[n] for n in bool_out))
        self._bout_buf = (bool_t * len(bool_out))()
        self._n_bout = c_size_t(len(bool_out))
        self._one_vr = (c_uint * 1)()
        self._one_buf = (c_double * 1)()
        #: names of output_vector()'s entries: the Real outputs, then the Boolean ones as 0.0/1.0
        self.output_vector_names = tuple(real_out) + tuple(bool_out)
        self._vec = np.zeros(len(real_out) + len(bool_out))
        self._vec_ptr = self._vec.ctypes.data_as(POINTER(c_double))
        self._n_real = len(real_out)
        # the hot path's four calls (set_inputs, do_step, output_vector), bound to their buffers
        self._step_t, self._step_h = c_double(), c_double()
        v3 = self.fmi_version == 3                         # FMI 3.0: nValues after each array
        n_in, n_out, n_bout = ((self._n4,), (self._n_out,), (self._n_bout,)) if v3 else ((), (), ())
        self._hot_set_inputs = hot(a["SetReal"], comp, self._in_vr, self._n4, self._in_buf, *n_in)
        self._hot_get_real = hot(a["GetReal"], comp, self._out_vr, self._n_out, self._vec_ptr, *n_out)
        self._hot_get_bool = hot(a["GetBoolean"], comp, self._bout_vr, self._n_bout, self._bout_buf, *n_bout)
        if self.interface == "cs":
            step_args = (comp, self._step_t, self._step_h, c_bool(True) if v3 else c_int(1))
            if v3:
                step_args += (*(ctypes.pointer(f) for f in self._step_flags), ctypes.pointer(self._last_time))
            self._hot_do_step = hot(a["DoStep"], *step_args)
        self._one_ibuf = (bool_t * 1)()
        self._n1 = c_size_t(1)
        nx = len(STATE_NAMES)
        self._nx = c_size_t(nx)
        self._x_buf = (c_double * nx)()
        self._dx_buf = (c_double * nx)()
        nz = int(self.model_description.numberOfEventIndicators)  # 5 per feature point
        self._z_buf = (c_double * nz)()
        self._nz = c_size_t(nz)
        self._h_max = float(self.params.get("h_max", PARAMETER_DEFAULTS["h_max"]))
        # feature points: the active count (the FMU refuses a value that is not an integer
        # 1..MAX_FEATURES at initialisation; the clamp only sizes the buffers until then)
        nf = self.params.get("n_features", PARAMETER_DEFAULTS.get("n_features", 1.0))
        nf = min(max(int(nf) if math.isfinite(nf) else 1, 1), MAX_FEATURES)
        self._n_features = nf
        feat_real = [n for k in range(nf) for n in FEATURE_OUTPUT_NAMES[k]]
        feat_bool = list(FEATURE_VISIBLE_NAMES[:nf])
        self._feat_missing = [n for n in (*feat_real, *feat_bool) if n not in self.vr]
        if not self._feat_missing:
            self._feat_vr = (c_uint * (3 * nf))(*(self.vr[n] for n in feat_real))
            self._feat_buf = np.zeros(3 * nf)
            self._feat_ptr = self._feat_buf.ctypes.data_as(POINTER(c_double))
            self._n_feat_real = c_size_t(3 * nf)
            self._feat_bvr = (c_uint * nf)(*(self.vr[n] for n in feat_bool))
            self._feat_bbuf = (bool_t * nf)()
            self._n_feat_bool = c_size_t(nf)

    def _initialize(self) -> None:
        fmu, a = self._fmu, self._api
        if self.fmi_version == 2:
            self._call(a["SetupExperiment"], lambda: fmu.setupExperiment(startTime=self.start_time))
        if self.params:
            names = list(self.params)
            vrs, vals = [self.vr[n] for n in names], [self.params[n] for n in names]
            setter = fmu.setReal if self.fmi_version == 2 else fmu.setFloat64
            self._call(a["SetReal"], lambda: setter(vrs, vals))
        if self.fmi_version == 2:
            self._call(a["EnterInitializationMode"], fmu.enterInitializationMode)
        else:
            self._call(a["EnterInitializationMode"], lambda: fmu.enterInitializationMode(startTime=self.start_time))
        self._call(a["ExitInitializationMode"], fmu.exitInitializationMode)
        if self._log:  # Warning status (e.g. inertia violating the triangle inequality)
            import warnings

            warnings.warn(f"Helicopter FMU: {'; '.join(self._log)}", RuntimeWarning, stacklevel=3)
        if self.interface == "me":
            self._event_iteration()
            self._call(a["EnterContinuousTimeMode"], fmu.enterContinuousTimeMode)
            self._read_event_indicators()
            self._z_prev = list(self._z_buf)
        self._time = self.start_time

    def _event_iteration(self) -> None:
        fmu, name = self._fmu, self._api["NewDiscreteStates"]
        update = fmu.newDiscreteStates if self.fmi_version == 2 else fmu.updateDiscreteStates
        while True:
            info = self._call(name, update)
            if info[1]:  # terminateSimulation
                raise FMUError(name, None, ["the FMU asked to terminate"])
            if not info[0]:  # newDiscreteStatesNeeded / discreteStatesNeedUpdate
                break

    def _read_event_indicators(self) -> None:
        del self._log[:]
        self._check(self._api["GetEventIndicators"], self._raw_get_z(self._comp, self._z_buf, self._nz))

    # --- context manager ----------------------------------------------------------------------

    def __enter__(self) -> "Plant":
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Free every FMU state, the instance and the library handle (idempotent)."""
        fmu = self._fmu
        if fmu is None:
            return
        for s in list(self._states):
            s.free()
        self._states.clear()
        try:
            getattr(fmu, self._api["FreeInstance"])(fmu.component)
        finally:
            fmu.freeLibrary()
            self._fmu = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def _alive(self) -> None:
        if self._fmu is None:
            raise FMUError("Plant", None, ["the plant is closed"])

    # --- the hot path -------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulation time (s) of the plant, start_time + the sum of the steps taken."""
        return self._time

    def set_inputs(self, u: float, tau_x: float, tau_y: float, tau_z: float) -> None:
        """Set thrust u [N] and tau [N] (eq. 4). Non-finite values raise FMUError (not applied)."""
        del self._log[:]
        b = self._in_buf
        b[0], b[1], b[2], b[3] = u, tau_x, tau_y, tau_z
        status = self._hot_set_inputs()
        if status:
            self._check(self._api["SetReal"], status)

    def do_step(self, h: float) -> None:
        """Advance the plant by h seconds with the inputs held."""
        if self.interface == "cs":
            del self._log[:]
            self._step_t.value, self._step_h.value = self._time, h
            status = self._hot_do_step()
            if status:
                self._check(self._api["DoStep"], status)
            self._time += h
        else:
            self._me_step(h)

    def outputs(self) -> dict[str, float]:
        """All outputs of OUTPUT_NAMES by name (``visible`` as 0.0 / 1.0)."""
        return dict(zip(self.output_vector_names, self.output_vector().tolist()))

    def output_vector(self) -> np.ndarray:
        """All outputs in ``output_vector_names`` order (the Real outputs of OUTPUT_NAMES, then
        ``visible`` as 0.0 / 1.0), read into one array that is refreshed in place: the same
        array object on every call (copy it to keep a value). The loops' fast path: no dict."""
        del self._log[:]
        status = self._hot_get_real()
        if status:
            self._check(self._api["GetReal"], status)
        status = self._hot_get_bool()
        if status:
            self._check(self._api["GetBoolean"], status)
        v, n = self._vec, self._n_real
        for i, b in enumerate(self._bout_buf):
            v[n + i] = 1.0 if b else 0.0
        return v

    def outputs_array(self) -> np.ndarray:
        """The Real outputs (OUTPUT_NAMES without ``visible``, same order) as a new array."""
        return self.output_vector()[:self._n_real].copy()

    @property
    def n_features(self) -> int:
        """Number of active feature points (the ``n_features`` parameter, default 1)."""
        return self._n_features

    def features(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels, depths and visibility of the active feature points k = 1..n_features.

        Two calls into the FMU, whatever the number of points: one GetReal (fmi2GetReal /
        fmi3GetFloat64) for the 3 n Real outputs, one GetBoolean for the n visible flags.

        Returns
        -------
        pixels : numpy.ndarray, shape (n_features, 2), float64, px
            Row k - 1 is point k's ``(img_u, img_v)`` (point 1: ``img_u``, ``img_v``; point
            k >= 2: ``img_u_k``, ``img_v_k``): the projection of eq. 5, also when not visible
            (0 if the depth is exactly 0).
        depth : numpy.ndarray, shape (n_features,), float64, m
            Depth along the optical axis (``depth``, ``depth_k``); <= 0 behind the camera.
        visible : numpy.ndarray, shape (n_features,), bool
            ``visible``, ``visible_k``: depth > 0 and the pixel inside the image.

        New arrays on every call (unlike :meth:`output_vector`). Point 1's values are those of
        :meth:`outputs` (``img_u``, ``img_v``, ``depth``, ``visible``), bit for bit.
        """
        if self._feat_missing:
            raise FMUError("Plant.features", None, [f"the FMU lacks variables {self._feat_missing}"])
        self._alive()
        del self._log[:]
        status = self._raw_get_real(self._comp, self._feat_vr, self._n_feat_real, self._feat_ptr)
        if status:
            self._check(self._api["GetReal"], status)
        status = self._raw_get_bool(self._comp, self._feat_bvr, self._n_feat_bool, self._feat_bbuf)
        if status:
            self._check(self._api["GetBoolean"], status)
        y = self._feat_buf.reshape(-1, 3)
        return y[:, :2].copy(), y[:, 2].copy(), np.array([bool(b) for b in self._feat_bbuf])

    def _select(self, name: str):
        """Look ``name`` up and load its value reference into the one-element buffer."""
        v = self._vars.get(name)
        if v is None:
            raise KeyError(f"no variable {name!r} in the FMU")
        self._alive()
        del self._log[:]
        self._one_vr[0] = v.valueReference
        return v

    def get(self, name: str) -> float:
        """Any variable by name (parameters, inputs, outputs, der(...)); Booleans as 0.0/1.0."""
        v = self._select(name)
        if v.type == "Boolean":
            self._check(self._api["GetBoolean"], self._raw_get_bool(self._comp, self._one_vr, self._n1, self._one_ibuf))
            return 1.0 if self._one_ibuf[0] else 0.0
        self._check(self._api["GetReal"], self._raw_get_real(self._comp, self._one_vr, self._n1, self._one_buf))
        return float(self._one_buf[0])

    def set(self, name: str, value: float) -> None:
        """Set one Real variable by name (inputs; parameters are rejected by the FMU after init)."""
        self._select(name)
        self._one_buf[0] = value
        self._check(self._api["SetReal"], self._raw_set_real(self._comp, self._one_vr, self._n1, self._one_buf))

    # --- FMU state ----------------------------------------------------------------------------

    def get_state(self) -> PlantState:
        """Snapshot of the complete FMU state (fmi2GetFMUstate / fmi3GetFMUState) plus the
        driver's time."""
        self._alive()
        ptr = c_void_p()
        fmu, name = self._fmu, self._api["GetFMUstate"]
        self._call(name, lambda: getattr(fmu, name)(fmu.component, byref(ptr)))
        s = PlantState(self, ptr, self._time)
        self._states.append(s)
        return s

    def set_state(self, state: PlantState) -> None:
        """Restore a snapshot taken from this plant with :meth:`get_state`."""
        self._alive()
        if state._plant is not self or state._ptr is None:
            raise FMUError(self._api["SetFMUstate"], None, ["state of another Plant or already freed"])
        fmu, name = self._fmu, self._api["SetFMUstate"]
        self._call(name, lambda: getattr(fmu, name)(fmu.component, state._ptr))
        self._time = state.time
        if self.interface == "me":
            self._read_event_indicators()
            self._z_prev = list(self._z_buf)

    def serialize_state(self) -> bytes:
        """The current state as bytes: b'HVP1' + the driver time (float64) + the FMU's bytes."""
        s = self.get_state()
        try:
            fmu = self._fmu
            data = self._call(self._api["SerializeFMUstate"], lambda: fmu.serializeFMUState(s._ptr))
        finally:
            s.free()
        return _STATE_HEADER.pack(_STATE_MAGIC, self._time) + bytes(data)

    def deserialize_state(self, data: bytes) -> None:
        """Restore a state produced by :meth:`serialize_state` (of any Plant of the same FMU)."""
        self._alive()
        if len(data) < _STATE_HEADER.size or data[:4] != _STATE_MAGIC:
            raise FMUError(self._api["DeSerializeFMUstate"], None, ["not a serialized Plant state"])
        _, t = _STATE_HEADER.unpack_from(data)
        fmu = self._fmu
        st = self._call(
            self._api["DeSerializeFMUstate"], lambda: fmu.deserializeFMUState(data[_STATE_HEADER.size :])
        )
        tmp = PlantState(self, st, t)
        try:
            self.set_state(tmp)
        finally:
            tmp.free()

    def reset(self) -> None:
        """fmi2Reset / fmi3Reset, then initialise again with the same parameters: t = start_time,
        inputs 0."""
        self._alive()
        fmu = self._fmu
        self._call(self._api["Reset"], fmu.reset)
        self._initialize()

    # --- linearisation helpers ----------------------------------------------------------------

    def jacobian(self, unknowns: Sequence[str], knowns: Sequence[str]) -> np.ndarray:
        """d unknowns / d knowns from fmi2/3GetDirectionalDerivative (knowns: inputs or states;
        unknowns: Real outputs or der(...)). Shape (len(unknowns), len(knowns))."""
        self._alive()
        fmu = self._fmu
        uvr = [self.vr[n] for n in unknowns]
        kvr = [self.vr[n] for n in knowns]
        J = np.empty((len(uvr), len(kvr)))
        for j, k in enumerate(kvr):
            J[:, j] = self._call(
                self._api["GetDirectionalDerivative"], lambda: fmu.getDirectionalDerivative(uvr, [k], [1.0])
            )
        return J

    def continuous_states(self) -> np.ndarray:
        """ME only: the continuous-state vector (order STATE_NAMES)."""
        self._me_only()
        del self._log[:]
        self._check(self._api["GetContinuousStates"], self._raw_get_x(self._comp, self._x_buf, self._nx))
        return np.array(self._x_buf)

    def set_continuous_states(self, x: Iterable[float]) -> None:
        """ME only: set the continuous-state vector (order STATE_NAMES)."""
        self._me_only()
        xs = list(x)
        if len(xs) != len(STATE_NAMES):
            raise ValueError(f"need {len(STATE_NAMES)} states")
        for i, v in enumerate(xs):
            self._x_buf[i] = v
        del self._log[:]
        self._check(self._api["SetContinuousStates"], self._raw_set_x(self._comp, self._x_buf, self._nx))

    def derivatives(self) -> np.ndarray:
        """ME only: the state derivatives at the current state and inputs."""
        self._me_only()
        del self._log[:]
        self._check(self._api["GetDerivatives"], self._raw_get_dx(self._comp, self._dx_buf, self._nx))
        return np.array(self._dx_buf)

    def _me_only(self) -> None:
        self._alive()
        if self.interface != "me":
            raise FMUError("Plant", None, ["only available with interface='me'"])

    def _me_step(self, H: float) -> None:
        """Fixed-step RK4 over the ME interface, identical in arithmetic to the FMU's CS RK4."""
        if not (math.isfinite(H) and H >= 0.0):
            raise FMUError("do_step", None, [f"invalid step {H}"])
        if H == 0.0:
            return
        n = max(1, math.ceil(H / self._h_max * (1.0 - 1e-12)))
        h = H / n
        nx = len(STATE_NAMES)
        comp, xb, dxb, a = self._comp, self._x_buf, self._dx_buf, self._api
        del self._log[:]
        self._check(a["GetContinuousStates"], self._raw_get_x(comp, xb, self._nx))
        x = np.array(xb)
        t0 = self._time

        def f(t: float, xv: np.ndarray) -> np.ndarray:
            self._check(a["SetTime"], self._raw_set_time(comp, t))
            xb[:] = xv.tolist()
            self._check(a["SetContinuousStates"], self._raw_set_x(comp, xb, self._nx))
            self._check(a["GetDerivatives"], self._raw_get_dx(comp, dxb, self._nx))
            return np.array(dxb)

        for k in range(n):
            t = t0 + k * h
            k1 = f(t, x)
            k2 = f(t + 0.5 * h, x + 0.5 * h * k1)
            k3 = f(t + 0.5 * h, x + 0.5 * h * k2)
            k4 = f(t + h, x + h * k3)
            x = x + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
            q = x[6:10]
            x[6:10] = q / math.sqrt(float(q @ q))
            t_end = t0 + H if k == n - 1 else t + h
            self._check(a["SetTime"], self._raw_set_time(comp, t_end))
            xb[:] = x.tolist()
            self._check(a["SetContinuousStates"], self._raw_set_x(comp, xb, nx))
            enter, _term = self._call(a["CompletedIntegratorStep"], self._fmu.completedIntegratorStep)
            self._read_event_indicators()
            z = list(self._z_buf)
            if enter or any((a > 0) != (b > 0) or (a >= 0) != (b >= 0) for a, b in zip(z, self._z_prev)):
                fmu = self._fmu
                self._call(a["EnterEventMode"], fmu.enterEventMode)
                self._event_iteration()
                self._call(a["EnterContinuousTimeMode"], fmu.enterContinuousTimeMode)
            self._z_prev = z
        self._time = t0 + H
