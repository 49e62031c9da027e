"""What the law's outputs look like to their readers: the records whose vector fields are
filled with plain floats by the per-tick code and read as numpy arrays (FloatArray).

This module is never compiled (see setup.py): FloatArray is a descriptor, and the records that
use it are plain dataclasses. The per-tick modules construct them and hand them on.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple, Tuple, TypeVar

import numpy as np

from .so3 import Floats, r9, vec


class FloatArray:
    """A dataclass field (a descriptor) that the per-tick code fills with plain floats (a
    tuple; a row-major 9-tuple for a 3x3) and every reader sees as a float numpy array: the
    array is made on the first read and kept. A tick's outputs cost no numpy call until they
    are read (the daemon reads most of them for its log after the command is sent, some never).
    Arrays given are kept as they are; `raw(obj, name)` is the stored value, unconverted."""

    def __init__(self, shape: tuple | None = None) -> None:
        self.shape = shape

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: object, owner: object = None) -> Any:
        if obj is None:
            raise AttributeError(self.name)     # no class-level default: a required field
        d = obj.__dict__
        v = d[self.name]
        if type(v) is not np.ndarray and v is not None:
            v = np.array(v, dtype=float)
            if self.shape is not None:
                v = v.reshape(self.shape)
            d[self.name] = v
        return v

    def __set__(self, obj: object, value: Any) -> None:
        obj.__dict__[self.name] = value


_T = TypeVar("_T", bound=type)


def fast_init(cls: _T) -> _T:
    """Give a frozen dataclass built every tick an __init__ that stores its fields straight
    into the instance dict: the same signature, defaults and factories as the generated one,
    which calls object.__setattr__ per field (and through it FloatArray.__set__, a Python
    call). Measured: Estimate 3.2 -> 0.7 us, ObjectMotion 2.0 -> 0.5 us. The dataclass stays
    frozen to everyone else; a class with __post_init__ or InitVars keeps its own __init__."""
    assert isinstance(cls, type) and dataclasses.is_dataclass(cls)
    assert not hasattr(cls, "__post_init__"), f"{cls.__name__}: __post_init__ needs the generated __init__"
    args: list[str] = []
    body: list[str] = []
    ns: dict[str, Any] = {"_FACTORY": object()}
    for f in dataclasses.fields(cls):
        assert f.init and not f.kw_only, f"{cls.__name__}.{f.name}: not a plain init field"
        if f.default is not dataclasses.MISSING:
            ns[f"_d_{f.name}"] = f.default
            args.append(f"{f.name}=_d_{f.name}")
            body.append(f"    d[{f.name!r}] = {f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            ns[f"_f_{f.name}"] = f.default_factory
            args.append(f"{f.name}=_FACTORY")
            body.append(f"    d[{f.name!r}] = _f_{f.name}() if {f.name} is _FACTORY else {f.name}")
        else:
            args.append(f.name)
            body.append(f"    d[{f.name!r}] = {f.name}")
    exec(f"def __init__(self, {', '.join(args)}):\n    d = self.__dict__\n" + "\n".join(body) + "\n", ns)
    init = ns["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = cls.__init__.__doc__
    setattr(cls, "__init__", init)
    return cls


def raw(obj: object, name: str) -> Any:
    """The value stored in a FloatArray field: a tuple of floats or an array, as given."""
    return obj.__dict__[name]


@fast_init
@dataclass(frozen=True)
class ObjectMotion:
    """Pose and motion of the object frame {C}, all expressed in {W}. Arrays to readers
    (FloatArray: the estimator fills them with floats)."""
    p_WC: FloatArray = FloatArray()             # position of C in W [m]
    R_WC: FloatArray = FloatArray((3, 3))       # maps C into W
    v_WC: FloatArray = FloatArray()             # vC_W, linear velocity of C's origin [m/s]
    a_WC: FloatArray = FloatArray()             # aC_W, linear acceleration [m/s^2]
    w_WC: FloatArray = FloatArray()             # wC_W, angular velocity of C [rad/s]
    dw_WC: FloatArray = FloatArray()            # dwC_W, angular acceleration [rad/s^2]

    @staticmethod
    def still(p_WC, R_WC) -> "ObjectMotion":
        z = np.zeros(3)
        return ObjectMotion(np.asarray(p_WC, float), np.asarray(R_WC, float), z, z, z, z)

    @property
    def floats(self) -> "ObjectF":
        return ObjectF(vec(raw(self, "p_WC")), r9(raw(self, "R_WC")), vec(raw(self, "v_WC")),
                       vec(raw(self, "a_WC")), vec(raw(self, "w_WC")), vec(raw(self, "dw_WC")))


class ObjectF(NamedTuple):
    """ObjectMotion in plain floats (R_WC row-major 9)."""
    p_WC: Floats
    R_WC: Floats
    v_WC: Floats
    a_WC: Floats
    w_WC: Floats
    dw_WC: Floats

    def motion(self) -> ObjectMotion:
        return ObjectMotion(*self)


@fast_init
@dataclass(frozen=True)
class Relative:
    """The relative pose and twist of B in C at one instant (eq. 5-7). Arrays to readers
    (FloatArray: relative_f's floats)."""
    P: FloatArray = FloatArray()            # eq. (7): R_CW (p_WB - p_WC)
    R_CB: FloatArray = FloatArray((3, 3))   # R_CW R_WB
    R_CW: FloatArray = FloatArray((3, 3))
    wC: FloatArray = FloatArray()           # object's angular velocity in C: R_CW wC_W
    zeta: FloatArray = FloatArray()         # eq. (6b), 6-vector
    Cnu: FloatArray = FloatArray()          # eq. (5): J nu + zeta = [dP/dt; angular velocity of B rel. C, in C]

    @staticmethod
    def of(r: "RelativeF") -> "Relative":
        return Relative(*r)

    @property
    def floats(self) -> "RelativeF":
        return RelativeF(vec(raw(self, "P")), r9(raw(self, "R_CB")), r9(raw(self, "R_CW")),
                         vec(raw(self, "wC")), vec(raw(self, "zeta")), vec(raw(self, "Cnu")))


class RelativeF(NamedTuple):
    """Relative in plain floats (matrices row-major 9)."""
    P: Floats
    R_CB: Floats
    R_CW: Floats
    wC: Floats
    zeta: Floats
    Cnu: Floats


@fast_init
@dataclass(frozen=True)
class TdcTerms:
    """Arrays to readers (FloatArray: tdc_law's floats)."""
    tau: FloatArray = FloatArray()          # the requested wrench in B, eq. (26)
    H_hat: FloatArray = FloatArray()        # eq. (25)
    Cmu: FloatArray = FloatArray()          # eq. (27)
    Cx_e: FloatArray = FloatArray()         # [P_d - P; R_e]
    Cxdot_e: FloatArray = FloatArray()      # Cnu_d - Cnu


@fast_init
@dataclass(frozen=True)
class RefSample:
    """Arrays to readers (FloatArray: a reference may give plain floats)."""
    P_d: FloatArray = FloatArray()          # desired position of B in C [m]
    v_d: FloatArray = FloatArray()          # dP_d/dt [m/s]
    a_d: FloatArray = FloatArray()          # d2P_d/dt2 [m/s^2]
    R_d: FloatArray = FloatArray((3, 3))    # desired R_CB
    w_d: FloatArray = FloatArray()          # desired angular velocity of B relative to C, in C [rad/s]
    dw_d: FloatArray = FloatArray()         # its derivative [rad/s^2]

    @property
    def floats(self) -> Tuple[Floats, Floats, Floats, Floats]:
        """(P_d, R_d row-major 9, Cnu_d, Cx_dd_d) in plain floats, for the law (tdc.tdc_law)."""
        return (vec(raw(self, "P_d")), r9(raw(self, "R_d")), vec(raw(self, "v_d")) + vec(raw(self, "w_d")),
                vec(raw(self, "a_d")) + vec(raw(self, "dw_d")))

    @property
    def Cnu_d(self) -> np.ndarray:
        return np.concatenate((self.v_d, self.w_d))

    @property
    def Cx_dd_d(self) -> np.ndarray:
        return np.concatenate((self.a_d, self.dw_d))


@fast_init
@dataclass(frozen=True)
class Estimate:
    """The vectors are arrays to readers (FloatArray: the filters' floats until first read)."""
    ready: bool                  # vehicle and object both estimated
    p_WB: FloatArray = FloatArray()
    R_WB: FloatArray = FloatArray((3, 3))
    nu: FloatArray = FloatArray()
    nu_dot: FloatArray = FloatArray()        # acceleration over the last period for eq. (25); None: difference nu
    # (mypy takes FloatArray fields for fields with a default; they have none: __get__ refuses
    # class access, so dataclass makes them required. Hence the ignores on the next six.)
    obj: ObjectMotion | None  # type: ignore[misc]
    pose_age_s: float            # type: ignore[misc]  # t - stamp of the newest accepted pose (inf before the first)
    pose_stale: bool  # type: ignore[misc]
    pose_lost: bool  # type: ignore[misc]
    sigma_p_m: float             # type: ignore[misc]  # predicted 1-sigma of the object's position (per axis)
    sigma_theta_rad: float       # type: ignore[misc]  # and of its attitude
    H_B: FloatArray = FloatArray()           # the vehicle filter's lumped term (eq. 12)
    # the ready estimate in plain floats, as the law computes with it (step.py): (p_WB, R_WB
    # row-major 9, nu, nu_dot or None, relative.ObjectF); None when not ready
    floats: tuple | None = None
    # why the object estimate cannot be trusted although fresh (estimator._pose_fault): poses
    # that disagree with it persistently, or the lock on its stream lost; "" when none
    pose_fault: str = ""


