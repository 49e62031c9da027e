"""The one entry point of the control law: step(params, state, inputs) -> (state, outputs).

Pure: no clock, no I/O, no globals. The daemon, the offline runner and the log replay call it
identically. One tick: reference at t -> relative kinematics (Lemma 1) -> TDC (eq. 26) ->
actuation (ideal, or allocation to ArduSub commands with its forward model) -> next state,
whose tau(t-L) is the wrench the actuation really produces, not the one requested.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .estimator import initial_state as estimator_initial_state
from .guard import GuardParams, GuardState, GuardVerdict
from .guard import disengaged as guard_disengaged
from .guard import update as guard_update
from .estimator import update as estimator_update
from .relative import ObjectMotion, Relative, coupling_f, relative_f
from .so3 import r9, vec
from .views import FloatArray, fast_init
from .tdc import TdcGains, TdcState, TdcTerms, tdc_law
from .trajectory import Petal, RefSample


_Z6 = (0.0,) * 6


@fast_init
@dataclass(frozen=True)
class VehicleState:
    """The vehicle's pose and body twist as the controller sees them."""
    p_WB: np.ndarray    # position of B in W [m]
    R_WB: np.ndarray    # maps B into W
    nu: np.ndarray      # [v; w] in B [m/s, rad/s]


@dataclass(frozen=True)
class StepParams:
    gains: TdcGains = field(default_factory=TdcGains.paper)
    moving_object: bool = True      # False: the paper's compared controller (Remark 3)
    reference: Any = field(default_factory=Petal)
    actuation: Any = None           # None: ideal, the wrench reaches the body as computed
    estimator: Any = None           # None: inputs carry the truth; else estimator.EstimatorParams
    guard: GuardParams = field(default_factory=GuardParams)    # mode "off": none runs


@fast_init
@dataclass(frozen=True)
class StepState:
    tdc: TdcState = field(default_factory=TdcState)
    actuation: Any = None
    estimator: Any = None           # estimator.EstimatorState when params.estimator is set
    guard: GuardState | None = None  # None when params.guard.mode is "off"


@fast_init
@dataclass(frozen=True)
class StepInputs:
    t_ref: float                # seconds since the reference started
    vehicle: VehicleState | None = None     # the truth path (params.estimator None)
    obj: ObjectMotion | None = None
    # the sensing path: controller-clock time of the tick (None: t_ref) and the samples
    # (relsvc.core.samples) that arrived since the last tick
    t: float | None = None
    attitude: tuple = ()
    position: tuple = ()
    poses: tuple = ()
    # the pilot gain in force on the vehicle (ArduSub's PilotGain, from telemetry): MANUAL_CONTROL
    # is scaled by it; None: the actuation's configured gain
    pilot_gain: float | None = None
    # the diagonal of Mbar for this tick (the tune procedure's, relsvc/tune.py); None: the
    # configured gains'. An input, so that the log holds it and the replay repeats it.
    Mbar: tuple | None = None
    # the inertia the estimator's twist filter predicts with for this tick (the tune
    # procedure's identified M_eff, relsvc/tunehook.py); None: the configured [model] M. An
    # input for the same reason as Mbar.
    model_inertia: tuple | None = None


@fast_init
@dataclass(frozen=True)
class StepOutputs:
    """The wrenches are arrays to readers (views.FloatArray: the law's floats until first read)."""
    tau_req: np.ndarray = FloatArray()      # eq. (26), in B
    tau_applied: np.ndarray = FloatArray()  # what the actuation delivers over the next period (= tau(t-L) next tick)
    terms: TdcTerms | None      # None while the estimator is not ready (no wrench is computed)
    rel: Relative | None
    ref: RefSample
    commands: Any = None        # actuation commands (None when ideal)
    estimate: Any = None        # estimator.Estimate on the sensing path
    guard: GuardVerdict | None = None   # the stability guard's view of this tick (None: off)


def _six_floats(v) -> tuple:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]))


def initial_state(params: StepParams) -> StepState:
    act = None if params.actuation is None else params.actuation.initial_state()
    est = None if params.estimator is None else estimator_initial_state(params.estimator)
    return StepState(TdcState(), act, est, _guard_initial(params))


def _guard_initial(params: StepParams) -> GuardState | None:
    return None if params.guard.mode == "off" else GuardState()


def disengaged_state(params: StepParams, state: StepState) -> StepState:
    """The state for a tick in which our wrench is not what acts on the vehicle (not engaged,
    failsafe): the TDE's delayed values and the actuation model restart from rest, while the
    estimator keeps tracking, and the guard keeps its Mbar factors (its detector and a neutral
    verdict restart). The daemon applies it every such tick and logs that it did, so the
    replay does the same."""
    act = None if params.actuation is None else params.actuation.initial_state()
    g = _guard_initial(params) if state.guard is None else guard_disengaged(state.guard)
    return StepState(TdcState(), act, state.estimator, g)


def _at_rest(params: StepParams, state: StepState, est_state: Any, ref: RefSample, est: Any,
             verdict: GuardVerdict | None) -> tuple[StepState, StepOutputs]:
    """A tick that commands nothing (no estimate yet, or the guard's neutral): the zero
    wrench, the TDE kept unprimed."""
    zero = np.zeros(6)
    if params.actuation is None:
        act_state, commands, applied = None, None, zero
    else:
        act_state, commands, applied = params.actuation.allocate(state.actuation, _Z6)
    return (StepState(TdcState(vec(applied)), act_state, est_state, state.guard),
            StepOutputs(zero, applied, None, None, ref, commands, est, verdict))


def step(params: StepParams, state: StepState, inputs: StepInputs) -> tuple[StepState, StepOutputs]:
    ref = params.reference.sample(inputs.t_ref)
    tdc_state, est_state, est = state.tdc, state.estimator, None
    if params.estimator is None:
        veh = inputs.vehicle
        p_WB, R_WB, nu, of = vec(veh.p_WB), r9(veh.R_WB), vec(veh.nu), inputs.obj.floats
    else:
        t_now = inputs.t_ref if inputs.t is None else inputs.t
        est_state, est = estimator_update(params.estimator, state.estimator, t_now, inputs.attitude,
                                          inputs.position, inputs.poses, state.tdc.tau_prev,
                                          params.gains.floats[0],     # Mbar's floats: no numpy per tick
                                          inputs.model_inertia)
        if not est.ready:
            # no vehicle or object estimate yet: command nothing and keep the TDE unprimed
            return _at_rest(params, state, est_state, ref, est, None)
        p_WB, R_WB, nu, nd, of = est.floats
        if nd is not None and tdc_state.primed:
            # eq. (25) with the estimator's acceleration over the last period instead of the
            # backward difference of a noisy twist: nu(t-L) re-estimated as nu(t) - L nu_dot
            # (docs/estimator.md for why and for the numbers)
            L = params.gains.L
            tdc_state = TdcState(tdc_state.tau_prev, (nu[0] - L * nd[0], nu[1] - L * nd[1], nu[2] - L * nd[2],
                                                      nu[3] - L * nd[3], nu[4] - L * nd[4], nu[5] - L * nd[5]),
                                 tdc_state.coupling_prev, True)
    g = state.guard
    if g is not None and g.neutral:
        # the guard asked for neutral: the zero wrench until the state is disengaged
        return _at_rest(params, state, est_state, ref, est, GuardVerdict(_Z6, g.scale, True))
    # the law on plain floats (relative.py, tdc.py); arrays only for the outputs
    moving = params.moving_object
    rel = relative_f(p_WB, R_WB, nu, of, moving)
    coup = coupling_f(rel, nu, of, moving)
    Mbar = params.gains.floats[0] if inputs.Mbar is None else _six_floats(inputs.Mbar)
    Mbar_base = Mbar
    if g is not None and g.actions:
        # the guard's factors (1.0 on an axis it left alone: Mbar * 1.0 is Mbar exactly)
        sc = g.scale
        Mbar = (Mbar[0] * sc[0], Mbar[1] * sc[1], Mbar[2] * sc[2], Mbar[3] * sc[3], Mbar[4] * sc[4],
                Mbar[5] * sc[5])
    tau, H_hat, Cmu, Cx_e, Cxdot_e = tdc_law(params.gains, tdc_state, rel, nu, ref.floats, coup, Mbar)
    terms = TdcTerms(tau, H_hat, Cmu, Cx_e, Cxdot_e)
    if params.actuation is None:
        act_state, commands, applied = None, None, tau
    else:
        act_state, commands, applied = (
            params.actuation.allocate(state.actuation, tau) if inputs.pilot_gain is None else
            params.actuation.allocate(state.actuation, tau, pilot_gain=inputs.pilot_gain))
    verdict = None
    if g is not None:
        g, verdict = guard_update(params.guard, g, H_hat, Mbar_base, inputs.pilot_gain)
    new_state = StepState(TdcState(vec(applied), nu, coup, True), act_state, est_state, g)
    return new_state, StepOutputs(tau, applied, terms, Relative.of(rel), ref, commands, est, verdict)
