"""Rotations, frames, az/el and the exact measurement model (pure numpy, no GTSAM).

Everything physical lives here once; the factor graph, the Kalman reference, the simulator and
the calibration applier all call these functions.

Frames (all right-handed, see ``docs/conventions.md``):

* **L**, local level: North-East-Down. Azimuth from North toward East in [0, 2 pi), elevation
  above the horizon. ``u = (cosE cosA, cosE sinA, -sinE)``.
* **B**, deck: x bow, y starboard, z keel (down). ``R_LB = Rz(heading) Ry(pitch) Rx(roll)`` and
  ``u_L = R_LB u_B``; pitch bow-up positive, roll starboard-down positive.
* **T**, theodolite: nominally B, tilted by ``R_BT = Rz(A_c) Ry(-I) Rz(-A_c)``,
  ``u_B = R_BT u_T``. That rotation is exactly ``Exp((tilt_stbd, -tilt_bow, 0))`` with
  ``tilt_bow = I cos A_c`` and ``tilt_stbd = I sin A_c``; we use the rotation-vector form, which
  has no singularity at I = 0.

The reading model (the theodolite's error terms, applied to the instrument-frame az/el), each
term declared once in :mod:`inscal_fg.terms` (basis ``(fA, fE)`` and its derivative)::

    A_read = A_T + sum_j x_j fA_j(A_T, E_T)     e.g. g + c secE_T + b tanE_T
    E_read = E_T + sum_j x_j fE_j(A_T, E_T)     e.g. h + tf cosE_T + tx cotE_T

plus TPOINT's further alt-az terms (NRX ... CRY) and its harmonic terms (HASA2, HECE3, ...).

INS models: ``euler`` (the INS reports ``angle_true + offset`` for roll, pitch and heading) and
``level`` (the reported level frame is rotated, ``R_LB_reported = Exp(eps) R_LB_true`` with
``eps = (eps_n, eps_e, eps_d)`` about North, East, Down).

The INS time delay ``latency`` (either INS model): the INS values of a row stamped ``t_s`` are
the attitude at ``t_s - latency``, so the attitude at the sighting is the reported one at
``t_s + latency``, to second order ``att_rep(t_s) + latency * rate_rep(t_s) + latency^2 / 2 *
accel_rep(t_s)`` (``rates``, rad/s and rad/s^2, of roll, pitch and heading;
:meth:`inscal_fg.session.Session.latency_rates`; three columns: first order). Its internal value
is ``ms * ARCSEC`` (so every "arcsec" conversion of the parameter paths reads milliseconds).

All angles are radians inside this module; names without a unit suffix are radians.
Parameter vectors are ordered as :attr:`Model.params`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..plumbing.errors import EstimationError
from . import terms as _terms

ARCSEC = np.pi / (180.0 * 3600.0)
"""One arcsecond in radians."""

INS_PARAMS: dict[str, tuple[str, ...]] = {
    "euler": ("droll", "dpitch", "dheading"),
    "level": ("eps_n", "eps_e", "eps_d"),
}
THEODOLITE_PARAMS: tuple[str, ...] = ("tilt_bow", "tilt_stbd", "c", "b", "g", "h", "tf", "tx")
"""The basic theodolite terms (the tilt and the six reading terms of every pointing model)."""
TILT_PARAMS: tuple[str, ...] = ("tilt_bow", "tilt_stbd")
ALL_PARAMS: tuple[str, ...] = INS_PARAMS["euler"] + INS_PARAMS["level"] + THEODOLITE_PARAMS
"""The INS and basic theodolite names; :func:`is_param` also knows TPOINT's further terms
(``NRX ... CRY`` and the harmonic family, :mod:`inscal_fg.terms`)."""
DEFAULT_PARAMS: dict[str, tuple[str, ...]] = {
    "euler": ("droll", "dpitch", "dheading", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"),
    "level": ("eps_n", "eps_e", "eps_d", "tilt_bow", "tilt_stbd", "c", "b", "g", "h"),
}
"""The usual parameter set of each INS model (tube flexure tf, tx left out)."""
LATENCY = "latency"
"""The INS-to-theodolite time delay (ms; positive: the INS output is late), either INS model."""
LATENCY_S_PER_UNIT = 1e-3 / ARCSEC
"""Seconds per internal unit of ``latency``: its internal value is ``ms * ARCSEC``, so the
"arcsec" conversions of priors, fixed values, reports and files read milliseconds."""
PARAM_UNITS: dict[str, str] = {LATENCY: "ms"}
"""The unit of a parameter shown where it is not arcsec."""


def param_unit(name: str) -> str:
    """The unit a parameter's value and sigma are shown in: ``ms`` for latency, else arcsec."""
    return PARAM_UNITS.get(name, "arcsec")


def is_param(name: str, ins_model: str | None = None) -> bool:
    """True if ``name`` is a parameter: an INS offset (of ``ins_model``, or of either model) or
    a theodolite term of :mod:`inscal_fg.terms` (declared, or a harmonic term)."""
    ins = INS_PARAMS[ins_model] if ins_model else INS_PARAMS["euler"] + INS_PARAMS["level"]
    return name in ins or name == LATENCY or _terms.is_term(name)


_EX = np.array([1.0, 0.0, 0.0])
_EY = np.array([0.0, 1.0, 0.0])
_EZ = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------
def wrap_pi(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles (rad) into [-pi, pi)."""
    return (np.asarray(angle, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def wrap_2pi(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles (rad) into [0, 2 pi)."""
    a = np.asarray(angle, dtype=float) % (2.0 * np.pi)
    # `%` can return exactly 2 pi for tiny negative inputs
    return np.where(a >= 2.0 * np.pi, 0.0, a)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[v]x`` of vectors ``v`` (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _mv(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Matrix (..., 3, 3) times vector (..., 3)."""
    return np.einsum("...ij,...j->...i", R, v)


def _mtv(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Transposed matrix (..., 3, 3) times vector (..., 3)."""
    return np.einsum("...ji,...j->...i", R, v)


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    """Active rotation about x by ``angle`` (rad), broadcast -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    """Active rotation about y by ``angle`` (rad), broadcast -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Active rotation about z by ``angle`` (rad), broadcast -> (..., 3, 3)."""
    a = np.asarray(angle, dtype=float)
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


# --------------------------------------------------------------------------------------------
# SO(3): exponential, logarithm, left Jacobian
# --------------------------------------------------------------------------------------------
def _rodrigues_coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3, with Taylor series below t = 1e-4."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / ts**2)
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / ts**3)
    return a, b, c


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors (Rodrigues), (..., 3) -> (..., 3, 3).

    Same convention as ``gtsam.Rot3.Expmap``: the rotation by |v| about v / |v|.
    """
    v = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(v, axis=-1)
    a, b, _ = _rodrigues_coefficients(theta)
    K = skew(v)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(v) of SO(3): ``Exp(v + d) ~ Exp(J_l(v) d) Exp(v)``."""
    v = np.asarray(rotvec, dtype=float)
    theta = np.linalg.norm(v, axis=-1)
    _, b, c = _rodrigues_coefficients(theta)
    K = skew(v)
    return np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (..., 3, 3) -> (..., 3), angle in [0, pi)."""
    R = np.asarray(R, dtype=float)
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_t)
    w = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    a, _, _ = _rodrigues_coefficients(theta)
    if np.any(theta > np.pi - 1e-6):
        raise ValueError("so3_log: rotation angle too close to pi for this implementation")
    return w / (2.0 * a[..., None])


# --------------------------------------------------------------------------------------------
# Attitude and directions
# --------------------------------------------------------------------------------------------
def attitude_matrix(roll: np.ndarray, pitch: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``R_LB = Rz(heading) Ry(pitch) Rx(roll)`` (rad), broadcast -> (..., 3, 3)."""
    return rot_z(heading) @ rot_y(pitch) @ rot_x(roll)


def attitude_from_matrix(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, heading) in rad of ``R_LB``; heading in [0, 2 pi), |pitch| < pi/2."""
    R = np.asarray(R, dtype=float)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    heading = wrap_2pi(np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    return roll, pitch, heading


def azel_to_vector(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Unit vectors ``(cosE cosA, cosE sinA, -sinE)`` of az/el (rad) -> (..., 3)."""
    az = np.asarray(az, dtype=float)
    el = np.asarray(el, dtype=float)
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), -np.sin(el)], -1)


def vector_to_azel(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(az in [0, 2 pi), el in [-pi/2, pi/2]) of vectors (..., 3); need not be unit."""
    u = np.asarray(u, dtype=float)
    rho = np.hypot(u[..., 0], u[..., 1])
    return wrap_2pi(np.arctan2(u[..., 1], u[..., 0])), np.arctan2(-u[..., 2], rho)


def tilt_rotvec(tilt_bow: np.ndarray | float, tilt_stbd: np.ndarray | float) -> np.ndarray:
    """Rotation vector of ``R_BT``: ``(tilt_stbd, -tilt_bow, 0)`` (rad)."""
    tb = np.asarray(tilt_bow, dtype=float)
    ts = np.asarray(tilt_stbd, dtype=float)
    tb, ts = np.broadcast_arrays(tb, ts)
    return np.stack([ts, -tb, np.zeros_like(tb)], -1)


def tilt_polar(tilt_bow: float, tilt_stbd: float) -> tuple[float, float]:
    """(I, A_c): tilt magnitude and its deck azimuth in [0, 2 pi) from the Cartesian pair."""
    return float(np.hypot(tilt_bow, tilt_stbd)), float(wrap_2pi(np.arctan2(tilt_stbd, tilt_bow)))


# --------------------------------------------------------------------------------------------
# The exact forward model
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Model:
    """Which INS model and which parameters are estimated (the rest are held at zero or at
    the values given to :func:`predict_reading` through ``fixed``)."""

    ins_model: str = "euler"
    params: tuple[str, ...] | None = None  # None: DEFAULT_PARAMS[ins_model]

    def __post_init__(self) -> None:
        if self.ins_model not in INS_PARAMS:
            raise ValueError(f"ins_model must be 'euler' or 'level', not {self.ins_model!r}")
        if self.params is None:
            object.__setattr__(self, "params", DEFAULT_PARAMS[self.ins_model])
        object.__setattr__(self, "params", tuple(self.params))
        for name in self.params:
            if name in INS_PARAMS[self.ins_model] or name == LATENCY or _terms.is_term(name):
                continue
            other = "level" if self.ins_model == "euler" else "euler"
            if name in INS_PARAMS[other]:
                hint = f"; it belongs to the '{other}' INS model"
            else:
                try:
                    _terms.lookup(name)
                except ValueError as err:
                    hint = f" ({err}); INS terms: {' '.join(INS_PARAMS[self.ins_model])}"
            raise ValueError(f"unknown parameter {name!r} for ins_model {self.ins_model!r}{hint}")
        if len(set(self.params)) != len(self.params):
            raise ValueError(f"parameter listed twice in {self.params}")

    @property
    def k(self) -> int:
        return len(self.params)

    def index(self, name: str) -> int:
        return self.params.index(name)

    @property
    def reading_terms(self) -> tuple[str, ...]:
        """The estimated reading terms (theodolite terms other than the tilt), in model order."""
        skip = INS_PARAMS[self.ins_model] + TILT_PARAMS + (LATENCY,)
        return tuple(n for n in self.params if n not in skip)


def _values(
    model: Model, x: np.ndarray, fixed: dict[str, float] | None, n: int
) -> dict[str, np.ndarray | float]:
    """Every parameter of the model's INS group and the theodolite (rad): floats where the value
    is the same for all sightings (the usual constant-bias case, which keeps the rotations 3x3),
    (n,) arrays where ``x`` is (N, k) or a fixed value is per sighting."""
    x = np.asarray(x, dtype=float)
    if x.shape[-1] != model.k:
        raise ValueError(f"parameter vector has {x.shape[-1]} entries, model has {model.k}")
    if x.ndim == 2 and x.shape[0] != n:
        raise ValueError(f"per-sighting parameters have {x.shape[0]} rows, expected {n}")
    vals: dict[str, np.ndarray | float] = dict.fromkeys(
        INS_PARAMS[model.ins_model] + TILT_PARAMS + (LATENCY,), 0.0
    )
    other = INS_PARAMS["level" if model.ins_model == "euler" else "euler"]
    for name, v in (fixed or {}).items():
        if name in other:
            continue  # the other INS model's offsets do not enter this model
        if name not in vals:
            _terms.lookup(name)  # an unknown name is an error, never silently ignored
        a = np.asarray(v, dtype=float)
        vals[name] = float(a) if a.ndim == 0 else np.broadcast_to(a, (n,))
    for j, name in enumerate(model.params):
        vals[name] = float(x[j]) if x.ndim == 1 else x[:, j]
    return vals


_NOT_READING = frozenset(INS_PARAMS["euler"] + INS_PARAMS["level"] + (LATENCY,))


def _reading_terms(vals: dict[str, np.ndarray | float]) -> list[tuple[_terms.Term, object]]:
    """The reading terms among ``vals`` with their values: declared terms in table order (the
    order of the sums in the model), then harmonic terms in the order given."""
    out = [(_terms.TERMS[n], vals[n]) for n in _terms.READING_TERM_NAMES if n in vals]
    for name, v in vals.items():
        if name not in _terms.TERMS and name not in _NOT_READING:
            out.append((_terms.lookup(name), v))
    return out


def _apply_reading(
    reading: list[tuple[_terms.Term, object]], t: _terms.Angles
) -> tuple[np.ndarray, np.ndarray]:
    """``(A_read - A_T, E_read - E_T)`` of the reading terms at the instrument direction t."""
    dA: np.ndarray | float = 0.0
    dE: np.ndarray | float = 0.0
    for term, value in reading:
        fa, fe = term.basis(t)
        if not (isinstance(fa, float) and fa == 0.0):
            dA = dA + value * fa
        if not (isinstance(fe, float) and fe == 0.0):
            dE = dE + value * fe
    return dA, dE


def _reading_slope(
    reading: list[tuple[_terms.Term, object]], t: _terms.Angles
) -> tuple[object, object, object, object]:
    """d(A_read, E_read)/d(A_T, E_T) of the reading model: ``(1 + sum x dfA/dA, sum x dfA/dE,
    sum x dfE/dA, 1 + sum x dfE/dE)``; entries with no contribution stay Python floats."""
    m = [1.0, 0.0, 0.0, 1.0]
    for term, value in reading:
        for i, d in enumerate(term.derivative(t)):
            if not (isinstance(d, float) and d == 0.0):
                m[i] = m[i] + value * d
    return m[0], m[1], m[2], m[3]


def _full_values(
    model: Model, x: np.ndarray, fixed: dict[str, float] | None, n: int
) -> dict[str, np.ndarray]:
    """Like :func:`_values` but every entry an (n,) array."""
    return {k: np.broadcast_to(v, (n,)) for k, v in _values(model, x, fixed, n).items()}


# Vectors of many sightings are handled as 3-tuples of (N,) arrays: component arithmetic is
# several times faster than (N, 3, 3) stacks, and a matrix that is the same for all sightings
# stays a single 3x3 (its entries broadcast as scalars).
def _mat_vec(M: np.ndarray, v: tuple) -> tuple:
    """M v for M (3, 3) or (N, 3, 3) and v a 3-tuple of arrays."""
    return tuple(M[..., i, 0] * v[0] + M[..., i, 1] * v[1] + M[..., i, 2] * v[2] for i in range(3))


def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class _ZYX:
    """``R = Rz(psi) Ry(theta) Rx(phi)`` of N sightings, applied by components."""

    def __init__(self, phi: np.ndarray, theta: np.ndarray, psi: np.ndarray) -> None:
        self.cf, self.sf = np.cos(phi), np.sin(phi)
        self.ct, self.st = np.cos(theta), np.sin(theta)
        self.cp, self.sp = np.cos(psi), np.sin(psi)

    def rz_t(self, v: tuple) -> tuple:
        return (self.cp * v[0] + self.sp * v[1], self.cp * v[1] - self.sp * v[0], v[2])

    def ry_t(self, v: tuple) -> tuple:
        return (self.ct * v[0] - self.st * v[2], v[1], self.st * v[0] + self.ct * v[2])

    def rx_t(self, v: tuple) -> tuple:
        return (v[0], self.cf * v[1] + self.sf * v[2], self.cf * v[2] - self.sf * v[1])

    def t(self, v: tuple) -> tuple:
        """R^T v."""
        return self.rx_t(self.ry_t(self.rz_t(v)))


def predict_reading(
    ref_az: np.ndarray,
    ref_el: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
    x: np.ndarray,
    model: Model,
    fixed: dict[str, float] | None = None,
    jacobian: bool = False,
    rates: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Predict the theodolite reading of N sightings, exactly.

    Parameters
    ----------
    ref_az, ref_el : (N,) true local-level direction of the star (rad), refraction included.
    roll, pitch, heading : (N,) INS-*reported* attitude (rad).
    x : (k,) or (N, k) parameter values (rad) in the order of ``model.params``; an (N, k) array
        gives each sighting its own values (time-varying biases).
    fixed : values (rad) of parameters not estimated; missing ones are zero.
    jacobian : also return d(reading)/dx, shape (N, 2, k), rows (azimuth, elevation).
    rates : (N, 3) rates of the reported roll, pitch and heading (rad/s), for ``latency``: the
        attitude at the sighting is ``reported + latency * rates`` (first order; None: zero
        rates, so latency has no effect and a zero partial); (N, 6) with their second
        derivatives (rad/s^2) after them: ``+ latency^2 / 2 * accels`` (second order,
        :func:`delayed_attitude`).

    Returns
    -------
    (az_read in [0, 2 pi), el_read, J or None)
    """
    ref_az = np.atleast_1d(np.asarray(ref_az, dtype=float))
    ref_el = np.atleast_1d(np.asarray(ref_el, dtype=float))
    n = ref_az.shape[0]
    v = _values(model, x, fixed, n)
    ce = np.cos(ref_el)
    u_L = (ce * np.cos(ref_az), ce * np.sin(ref_az), -np.sin(ref_el))

    # the INS time delay: the reported attitude at t_s + latency (to second order)
    if rates is not None:
        rates = np.asarray(rates, dtype=float)
        dt_s = np.asarray(v[LATENCY]) * LATENCY_S_PER_UNIT
        roll, pitch, heading = delayed_attitude(roll, pitch, heading, dt_s, rates)
    # INS: the true deck attitude from the reported one, then u_B = R_LB_true^T u_L
    if model.ins_model == "euler":
        R = _ZYX(
            np.asarray(roll) - v["droll"],
            np.asarray(pitch) - v["dpitch"],
            np.asarray(heading) - v["dheading"],
        )
        a = R.rz_t(u_L)
        b = R.ry_t(a)  # = Rx u_B
        u_B = R.rx_t(b)
        if jacobian:
            # offsets enter with a minus sign:  d u_B/d droll = e_x x u_B,
            # d u_B/d dpitch = Rx^T (e_y x Rx u_B),  d u_B/d dheading = R^T (e_z x u_L)
            zero = np.zeros(n)
            d_ins = {
                "droll": (zero, -u_B[2], u_B[1]),
                "dpitch": R.rx_t((b[2], zero, -b[0])),
                "dheading": R.rx_t(R.ry_t((-a[1], a[0], zero))),
            }
            # d u_B / d (reported roll, pitch, heading): minus the offsets' partials
            d_att = tuple(tuple(-c for c in d_ins[m]) for m in INS_PARAMS["euler"])
    else:
        eps = np.stack(np.broadcast_arrays(v["eps_n"], v["eps_e"], v["eps_d"]), -1)
        R_rep = _ZYX(np.asarray(roll), np.asarray(pitch), np.asarray(heading))
        w = _mat_vec(so3_exp(eps), u_L)
        u_B = R_rep.t(w)
        if jacobian and LATENCY in model.params:
            # u_B = Rx^T Ry^T Rz^T w: the same partials as the euler offsets', sign reversed
            zero = np.zeros(n)
            a = R_rep.rz_t(w)
            b = R_rep.ry_t(a)
            d_att = (
                (zero, u_B[2], -u_B[1]),
                R_rep.rx_t((-b[2], zero, b[0])),
                R_rep.rx_t(R_rep.ry_t((a[1], -a[0], zero))),
            )
        if jacobian:
            # u_B = R_rep^T Exp(eps) u_L ;  d u_B/d eps_j = -R_rep^T (w x J_l(eps)[:, j])
            Jl = so3_left_jacobian(eps)
            d_ins = {}
            for j, name in enumerate(("eps_n", "eps_e", "eps_d")):
                col = (Jl[..., 0, j], Jl[..., 1, j], Jl[..., 2, j])
                d = R_rep.t(_cross(w, col))
                d_ins[name] = (-d[0], -d[1], -d[2])
    if jacobian and LATENCY in model.params:
        # d u_B / d latency = sum_i (d u_B / d att_i) rate_i * LATENCY_S_PER_UNIT
        if rates is None:
            d_ins[LATENCY] = (np.zeros(n), np.zeros(n), np.zeros(n))
        else:
            # d att_i / d latency = (rate_i + latency * accel_i) * LATENCY_S_PER_UNIT
            slope = latency_slope(rates, dt_s)
            k_r = [slope[:, i] * LATENCY_S_PER_UNIT for i in range(3)]
            d_ins[LATENCY] = tuple(
                k_r[0] * d_att[0][c] + k_r[1] * d_att[1][c] + k_r[2] * d_att[2][c] for c in range(3)
            )

    # theodolite tilt: u_T = Exp(-tau) u_B, tau = (tilt_stbd, -tilt_bow, 0)
    tau = tilt_rotvec(v["tilt_bow"], v["tilt_stbd"])
    E_minus = so3_exp(-tau)
    u_T = _mat_vec(E_minus, u_B)
    rho2 = u_T[0] * u_T[0] + u_T[1] * u_T[1]
    rho = np.sqrt(rho2)
    az_T = np.arctan2(u_T[1], u_T[0])
    el_T = np.arctan2(-u_T[2], rho)

    # the reading terms (inscal_fg.terms): A_read = A_T + sum x fA, E_read = E_T + sum x fE
    t = _terms.Angles(az_T, el_T)
    reading = _reading_terms(v)
    dA_read, dE_read = _apply_reading(reading, t)
    az_read = wrap_2pi(az_T + dA_read)
    el_read = el_T + dE_read
    if not jacobian:
        return az_read, el_read, None

    # chain rule: reading <- (az_T, el_T) <- u_T <- {u_B <- INS params, tilt}
    r2 = rho2 + u_T[2] * u_T[2]
    daz_du = (-u_T[1] / rho2, u_T[0] / rho2)  # the z component is 0
    k_el = u_T[2] / (rho * r2)
    del_du = (k_el * u_T[0], k_el * u_T[1], -rho / r2)
    m_aa, m_ae, m_ea, m_ee = _reading_slope(reading, t)  # d(A_read, E_read)/d(A_T, E_T)
    az_free = isinstance(m_aa, float) and m_aa == 1.0 and isinstance(m_ea, float) and m_ea == 0.0

    def through_direction(du_T: tuple) -> tuple[np.ndarray, np.ndarray]:
        dAT = daz_du[0] * du_T[0] + daz_du[1] * du_T[1]
        dET = del_du[0] * du_T[0] + del_du[1] * du_T[1] + del_du[2] * du_T[2]
        if az_free:  # no reading term depends on the azimuth (the usual model)
            return dAT + m_ae * dET, m_ee * dET
        return m_aa * dAT + m_ae * dET, m_ea * dAT + m_ee * dET

    J = np.empty((n, 2, model.k))
    Jl_tilt = None
    for j, name in enumerate(model.params):
        if name in d_ins:
            dA, dE = through_direction(_mat_vec(E_minus, d_ins[name]))
        elif name in ("tilt_bow", "tilt_stbd"):
            if Jl_tilt is None:
                # d u_T/d tau = [u_T]x J_l(-tau); d tau/d tilt_stbd = e_x, d tau/d tilt_bow = -e_y
                Jl_tilt = so3_left_jacobian(-tau)
            i = 0 if name == "tilt_stbd" else 1
            du = _cross(u_T, (Jl_tilt[..., 0, i], Jl_tilt[..., 1, i], Jl_tilt[..., 2, i]))
            if name == "tilt_bow":
                du = (-du[0], -du[1], -du[2])
            dA, dE = through_direction(du)
        else:  # a reading term: its basis at the instrument direction
            dA, dE = _terms.lookup(name).basis(t)
        J[:, 0, j] = dA
        J[:, 1, j] = dE
    return az_read, el_read, J


def sky_residual(
    obs_az: np.ndarray, obs_el: np.ndarray, pred_az: np.ndarray, pred_el: np.ndarray
) -> np.ndarray:
    """Residual on the sky, observed minus predicted (rad), shape (N, 2):
    ``(wrap(obs_az - pred_az) cos(obs_el), obs_el - pred_el)``."""
    daz = wrap_pi(np.asarray(obs_az) - np.asarray(pred_az)) * np.cos(obs_el)
    return np.stack([daz, np.asarray(obs_el, dtype=float) - pred_el], -1)


def delayed_attitude(roll, pitch, heading, dt_s, rates: np.ndarray):
    """The reported attitude at ``t_s + dt_s`` (rad) from its value, rates (rad/s) and, where
    ``rates`` has six columns, second derivatives (rad/s^2) at ``t_s``: ``att + dt_s rate +
    dt_s^2 / 2 accel`` (a Taylor step; three columns: first order). ``dt_s`` scalar or per
    row."""
    out = []
    for i, a in enumerate((roll, pitch, heading)):
        step = dt_s * rates[:, i]
        if rates.shape[1] == 6:
            step = step + 0.5 * dt_s * dt_s * rates[:, 3 + i]
        out.append(np.asarray(a) + step)
    return tuple(out)


def latency_slope(rates: np.ndarray, dt_s) -> np.ndarray:
    """(N, 3) rad/s: d(delayed attitude)/d dt_s at ``dt_s``: the rates, plus ``dt_s`` times the
    second derivatives where ``rates`` has six columns (:func:`delayed_attitude`)."""
    if rates.shape[1] == 6:
        return rates[:, :3] + np.reshape(dt_s, (-1, 1)) * rates[:, 3:]
    return rates[:, :3]


def residual_and_jacobian(
    obs_az: np.ndarray,
    obs_el: np.ndarray,
    ref_az: np.ndarray,
    ref_el: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
    x: np.ndarray,
    model: Model,
    fixed: dict[str, float] | None = None,
    jacobian: bool = True,
    rates: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Sky residual (N, 2) of the theodolite readings (rad) and, if asked, its Jacobian
    d r / d x (N, 2, k). The azimuth row is scaled by cos(obs_el), a constant of the data.
    ``rates``: the attitude rates for ``latency`` (:func:`predict_reading`)."""
    paz, pel, J = predict_reading(
        ref_az, ref_el, roll, pitch, heading, x, model, fixed, jacobian, rates
    )
    r = sky_residual(obs_az, obs_el, paz, pel)
    if J is None:
        return r, None
    J = -J
    J[:, 0, :] *= np.cos(np.asarray(obs_el, dtype=float))[:, None]
    return r, J


def check_finite_residuals(r: np.ndarray, row: np.ndarray, who: str = "") -> None:
    """EstimationError naming the session rows (the first ten) whose residuals ``r`` (N, 2)
    are not finite: a reading at the zenith or the horizon, where a tan E, sec E or cot E term
    of the model is infinite, or a NaN the input let through. One sum decides the usual case
    (a NaN or an infinity anywhere makes it non-finite)."""
    if np.isfinite(np.sum(r)):
        return
    bad = np.flatnonzero(~np.all(np.isfinite(r), axis=1))
    rows = ", ".join(str(int(x)) for x in np.asarray(row)[bad[:10]])
    more = f" and {bad.size - 10} more" if bad.size > 10 else ""
    raise EstimationError(
        f"{who}non-finite residual at session rows {rows}{more}: a reading at the zenith or the "
        "horizon, where a tan E, sec E or cot E term of the model is infinite, or NaN input; "
        "remove those sightings (or the term)"
    )


def correct_reading(
    read_az: np.ndarray,
    read_el: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
    x: np.ndarray,
    model: Model,
    fixed: dict[str, float] | None = None,
    iterations: int = 8,
    rates: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Invert the model: the local-level az/el (rad) of what the theodolite read, given the
    INS-reported attitude and calibrated parameters. The inverse of :func:`predict_reading`
    (the elevation terms tf and tx are inverted by Newton iteration). ``rates`` (N, 3) rad/s:
    the attitude rates that carry ``latency`` (None: no delay correction)."""
    read_az = np.atleast_1d(np.asarray(read_az, dtype=float))
    read_el = np.atleast_1d(np.asarray(read_el, dtype=float))
    n = read_az.shape[0]
    v = _full_values(model, x, fixed, n)
    if rates is not None:
        rates = np.asarray(rates, dtype=float)
        dt_s = v[LATENCY] * LATENCY_S_PER_UNIT
        roll, pitch, heading = delayed_attitude(roll, pitch, heading, dt_s, rates)
    # (A_read, E_read) = (A_T, E_T) + reading terms  ->  solve for (A_T, E_T) by Newton's
    # method with the model's own 2x2 slope (the terms are small: a few steps suffice)
    reading = _reading_terms(v)
    az_T, el_T = read_az.copy(), read_el.copy()
    if "h" in v:
        el_T = el_T - v["h"]
    for _ in range(iterations if reading else 0):
        t = _terms.Angles(az_T, el_T)
        dA, dE = _apply_reading(reading, t)
        fa = wrap_pi(az_T + dA - read_az)
        fe = el_T + dE - read_el
        m_aa, m_ae, m_ea, m_ee = _reading_slope(reading, t)
        det = m_aa * m_ee - m_ae * m_ea
        d_el = (m_aa * fe - m_ea * fa) / det
        d_az = (m_ee * fa - m_ae * fe) / det
        az_T, el_T = az_T - d_az, el_T - d_el
    u_B = _mv(so3_exp(tilt_rotvec(v["tilt_bow"], v["tilt_stbd"])), azel_to_vector(az_T, el_T))
    if model.ins_model == "euler":
        R = attitude_matrix(roll - v["droll"], pitch - v["dpitch"], heading - v["dheading"])
        u_L = _mv(R, u_B)
    else:
        eps = np.stack([v["eps_n"], v["eps_e"], v["eps_d"]], -1)
        u_L = _mtv(so3_exp(eps), _mv(attitude_matrix(roll, pitch, heading), u_B))
    return vector_to_azel(u_L)


def reading_to_level(
    read_az: np.ndarray,
    read_el: np.ndarray,
    roll: np.ndarray,
    pitch: np.ndarray,
    heading: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Carry raw readings into the local level frame with the reported attitude only
    (no error model): the paper's "measured" star az/el (its step 1)."""
    u_L = _mv(attitude_matrix(roll, pitch, heading), azel_to_vector(read_az, read_el))
    return vector_to_azel(u_L)


def params_vector(model: Model, values_arcsec: dict[str, float]) -> np.ndarray:
    """Parameter vector (rad) in model order from a {name: arcsec} dict (missing -> 0)."""
    return np.array([values_arcsec.get(name, 0.0) * ARCSEC for name in model.params])


def params_dict(model: Model, x_rad: Sequence[float]) -> dict[str, float]:
    """{name: arcsec} from a parameter vector (rad) in model order."""
    return {name: float(v) / ARCSEC for name, v in zip(model.params, x_rad, strict=True)}


# --------------------------------------------------------------------------------------------
# The paper's linearized formulas (kept for the Kalman reference and to show their error)
# --------------------------------------------------------------------------------------------
def paper_theodolite_correction(
    az: np.ndarray,
    el: np.ndarray,
    tilt: float = 0.0,
    tilt_az: float = 0.0,
    c: float = 0.0,
    b: float = 0.0,
    g: float = 0.0,
    h: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. (1)-(2): the correction (dA, dE) to a reading at deck az/el (rad).

    ``dA = -g - c secE - b tanE - I sin(A - A_c) tanE`` (1),
    ``dE = -h - I cos(A - A_c)`` (2).
    With c = g = b = h = 0 these are eq. (3)-(4). True deck direction ~ reading + correction.
    """
    az = np.asarray(az, dtype=float)
    el = np.asarray(el, dtype=float)
    dA = -g - c / np.cos(el) - b * np.tan(el) - tilt * np.sin(az - tilt_az) * np.tan(el)  # (1)
    dE = -h - tilt * np.cos(az - tilt_az)  # (2)
    return dA, dE


def paper_tilt_components(tilt: float, tilt_az: float) -> tuple[float, float]:
    """Paper eq. (5)-(6): ``Sa = I cos A_c``, ``Ps = I sin A_c`` (the Cartesian tilt pair)."""
    return tilt * np.cos(tilt_az), tilt * np.sin(tilt_az)  # (5), (6)


def paper_level_elevation_error(az: np.ndarray, d_sa: float, d_ps: float) -> np.ndarray:
    """Paper section 2.3: elevation deviation of a level error (Sa, Ps) at azimuth A:
    ``dG = sqrt(dSa^2 + dPs^2) cos(A - A_c)`` with ``A_c = atan2(dPs, dSa)``, i.e.
    ``dG = dSa cos A + dPs sin A`` (rad)."""
    az = np.asarray(az, dtype=float)
    mag = np.hypot(d_sa, d_ps)
    return mag * np.cos(az - np.arctan2(d_ps, d_sa))


def bridge_variance(q_rad: float, knot_s: float, w: np.ndarray) -> np.ndarray:
    """Variance (rad^2) of a random walk of intensity ``q`` about the straight line between its
    values at two knots ``knot_s`` apart, at the fraction ``w`` of the interval: the Brownian
    bridge's ``q^2 (t - t_j)(t_j+1 - t) / knot_s = q^2 knot_s w (1 - w)`` (e.g. Karatzas &
    Shreve, Brownian Motion and Stochastic Calculus, 1991, sec. 5.6.B). Zero at the knots."""
    w = np.clip(np.asarray(w, dtype=float), 0.0, 1.0)
    return q_rad**2 * knot_s * w * (1.0 - w)
