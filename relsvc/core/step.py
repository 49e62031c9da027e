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

from .relative import ObjectMotion, Relative, coupling, relative
from .tdc import TdcGains, TdcState, TdcTerms, tdc_law
from .trajectory import Petal, RefSample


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


@dataclass(frozen=True)
class StepState:
    tdc: TdcState = field(default_factory=TdcState)
    actuation: Any = None


@dataclass(frozen=True)
class StepInputs:
    t_ref: float                # seconds since the reference started
    vehicle: VehicleState
    obj: ObjectMotion


@dataclass(frozen=True)
class StepOutputs:
    tau_req: np.ndarray         # eq. (26), in B
    tau_applied: np.ndarray     # what the actuation delivers over the next period (= tau(t-L) next tick)
    terms: TdcTerms
    rel: Relative
    ref: RefSample
    commands: Any = None        # actuation commands (None when ideal)


def initial_state(params: StepParams) -> StepState:
    act = None if params.actuation is None else params.actuation.initial_state()
    return StepState(TdcState(), act)


def step(params: StepParams, state: StepState, inputs: StepInputs) -> tuple[StepState, StepOutputs]:
    veh, obj = inputs.vehicle, inputs.obj
    ref = params.reference.sample(inputs.t_ref)
    moving = params.moving_object
    rel = relative(veh.p_WB, veh.R_WB, veh.nu, obj, moving)
    coup = coupling(rel, veh.nu, obj, moving)
    terms = tdc_law(params.gains, state.tdc, rel, veh.nu, ref, coup)
    if params.actuation is None:
        act_state, commands, applied = None, None, terms.tau
    else:
        act_state, commands, applied = params.actuation.allocate(state.actuation, terms.tau)
    new_state = StepState(TdcState(applied, veh.nu, coup, True), act_state)
    return new_state, StepOutputs(terms.tau, applied, terms, rel, ref, commands)
