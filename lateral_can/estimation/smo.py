"""Sliding-mode observer of the EPS pinion angle, rate and lumped load torque (seed 4.2.1).

Model (3.2) with the friction lumped into the disturbance:

    x = [theta, theta'],  x' = A x + B u + D w,  y = C x = theta
    A = [[0, 1], [0, -b/J]],  B = [0, 1/J],  C = [1, 0],  u = tau_p,  D w = [0, -tau_d/J]
    J theta'' + b theta' = tau_p - tau_d        (tau_d = aligning moment + friction - driver torque)

Observer (4.3) with the switching term (4.12) in a boundary layer:

    xh' = A xh + B u + L e_y + s,   s = rho P^-1 C^T sat(e_y / phi),   e_y = y - C xh

`design_smo` reproduces the seed's design steps (4.7)-(4.13).  Two corrections to the seed:

* Disturbance.  The seed estimates D w as a low-pass of s (end of 4.2.1).  D w is not in
  the span of P^-1 C^T, so in sliding mode s2 carries only p2/(p2 + (b/J) p1) = 0.73 % of
  D w2 (that is `disturbance_seed`).  From the error dynamics, with w = L e_y + s,
  e2 = e1' + w1 and D w2 = e2' + (b/J) e2 + w2 hold exactly; filtered by
  F(s) = 1/(tau s + 1)^2 they give the rate error and the disturbance (`disturbance`).
* Sampling.  At 100 Hz a pure sign moves x1 by rho p1 dt = 0.21 rad per tick; the
  boundary layer phi defaults to the value that makes the discrete error dynamics
  critically damped (spectral radius 0.44 at 100 Hz).

Derivation: docs/derivations/smo_smc.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import numpy as np
import scipy.linalg

from ..models.eps import SEED_B_OVER_J, EpsParams
from ..numeric import FrozenParams, isfinite, new_tuple

SEED_GAINS = (10.0, 50.0)              # L, section 4.2.1
SEED_Q = ((1.0, 0.0), (0.0, 1000.0))   # Q, section 4.2.1
SEED_DW_GUESS = (0.0, 5.0)             # guessed D w bound, section 4.2.3
SEED_RHO = 350.0                       # section 4.2.3
DEFAULT_RHO_MARGIN = 2.0               # rho = margin * h_bar when no rho is given
# Per-tick gain of the x1 injection inside the boundary layer, rho p1 dt / phi.  0.5 puts
# the two eigenvalues of the discrete error dynamics together (about 0.44 at 100 Hz
# with the seed's L, Q, rho): the fastest non-oscillating error decay.
BOUNDARY_LAYER_STEP_GAIN = 0.5


class SmoDesign(NamedTuple):
    L: np.ndarray            # observer gains [l1, l2]
    A_o: np.ndarray          # A - L C, (4.7)
    eigenvalues: np.ndarray  # of A_o
    P: np.ndarray            # A_o^T P + P A_o = -Q, (4.8)
    P_inv: np.ndarray
    h_bar: float             # smallest bound with D w <= P^-1 C^T h_bar componentwise, (4.11)
    rho: float               # switching gain, rho > h_bar, (4.13)


def gains_for_poles(b_over_j: float, poles: Sequence[complex]) -> tuple[float, float]:
    """[l1, l2] placing the roots of s^2 + (l1 + b/J) s + (l1 b/J + l2), (4.7)."""
    if len(poles) != 2:
        raise ValueError("smo.poles must hold two poles")
    c1 = -(poles[0] + poles[1])
    c0 = poles[0] * poles[1]
    if abs(complex(c1).imag) > 1e-9 or abs(complex(c0).imag) > 1e-9:
        raise ValueError("smo.poles must be real or a complex-conjugate pair")
    l1 = complex(c1).real - b_over_j
    return l1, complex(c0).real - l1 * b_over_j


def design_smo(b_over_j: float = SEED_B_OVER_J, gains: Optional[Sequence[float]] = None,
               poles: Optional[Sequence[complex]] = None, q: Sequence[Sequence[float]] = SEED_Q,
               dw_guess: Sequence[float] = SEED_DW_GUESS, rho: Optional[float] = None) -> SmoDesign:
    """Steps 1-3 of 4.2.1: gains (given, or placed from `poles`), P from (4.8), h_bar and rho.

    With neither gains nor poles the seed's L = [10, 50] is used.  rho defaults to
    DEFAULT_RHO_MARGIN * h_bar; a rho <= h_bar is rejected since (4.13) then fails.
    """
    if not (isfinite(b_over_j) and b_over_j > 0.0):
        raise ValueError("smo.b_over_j must be > 0")
    if gains is not None and poles is not None:
        raise ValueError("smo.gains and smo.poles are exclusive")
    L = np.array(gains_for_poles(b_over_j, poles) if poles is not None else
                 (SEED_GAINS if gains is None else gains), dtype=float)
    if L.shape != (2,) or not np.all(np.isfinite(L)):
        raise ValueError("smo.gains must be two finite numbers")
    A = np.array([[0.0, 1.0], [0.0, -b_over_j]])
    C = np.array([1.0, 0.0])
    A_o = A - np.outer(L, C)
    eigenvalues = np.linalg.eigvals(A_o)
    if not np.all(eigenvalues.real < 0.0):
        raise ValueError(f"smo.gains must make A - L C Hurwitz, eigenvalues {eigenvalues}")
    Q = np.array(q, dtype=float)
    if Q.shape != (2, 2) or not np.allclose(Q, Q.T) or not np.all(np.linalg.eigvalsh(Q) > 0.0):
        raise ValueError("smo.q must be a symmetric positive definite 2x2 matrix")
    P = scipy.linalg.solve_continuous_lyapunov(A_o.T, -Q)
    P = 0.5 * (P + P.T)
    P_inv = np.linalg.inv(P)
    col = P_inv @ C
    dw = np.abs(np.asarray(dw_guess, dtype=float))
    if dw.shape != (2,) or not np.all(np.isfinite(dw)):
        raise ValueError("smo.dw_guess must be two finite numbers")
    h_bar = float(np.max(dw / np.abs(col)))
    rho = DEFAULT_RHO_MARGIN * h_bar if rho is None else float(rho)
    if not (isfinite(rho) and rho > h_bar):
        raise ValueError(f"smo.rho must exceed h_bar = {h_bar:.6g}, got {rho!r}")
    return SmoDesign(L, A_o, eigenvalues, P, P_inv, h_bar, rho)


@dataclass(frozen=True)
class SmoParams(FrozenParams):
    gains: tuple[float, float] = SEED_GAINS    # L
    q: tuple[tuple[float, float], tuple[float, float]] = SEED_Q
    dw_guess: tuple[float, float] = SEED_DW_GUESS
    rho: float = SEED_RHO
    boundary_layer: Optional[float] = None     # phi, rad; None: rho p1 dt / BOUNDARY_LAYER_STEP_GAIN per dt
    filter_tau: float = 0.02                   # s, F(s) = 1/(tau s + 1)^2 on the disturbance and rate error

    def __post_init__(self) -> None:
        for name in ("rho", "filter_tau"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and isfinite(value) and value > 0.0):
                raise ValueError(f"smo.{name} must be > 0, got {value!r}")
        if self.boundary_layer is not None and not (isfinite(self.boundary_layer) and self.boundary_layer > 0.0):
            raise ValueError(f"smo.boundary_layer must be > 0 or None, got {self.boundary_layer!r}")


class SmoResult(NamedTuple):
    """A SteeringObservation (first four fields) plus the observer's internals."""

    theta: float             # rad, xh1 + F e1
    rate: float              # rad/s, xh2 + F[e1' + w1]
    disturbance: float       # N m, tau_d estimate, -J F[(s + b/J)(e1' + w1) + w2]
    valid: bool
    s1: float                # rad/s, switching term (4.12)
    s2: float                # rad/s^2
    disturbance_seed: float  # N m, the seed's -J * LPF(s2) (under 1 % of tau_d: see module doc)
    e_y: float               # rad, output error y - xh1


class SlidingModeObserver:
    """Runtime observer (4.3)-(4.12): `step(dt, theta, torque)` at the control rate.

    `torque` is the pinion torque applied over the interval that ends now (the
    previous tick's request, or the measured EPS torque).  The linear part is
    integrated exactly with the torque and the injection held over the step (ZOH).
    `params` is the observer's tuning, `eps` the EPS model it assumes (J and b).
    """

    __slots__ = ("params", "eps", "design", "_a", "_inv_j", "_j", "_l1", "_l2", "_c1", "_c2", "_tau",
                 "_dt", "_k", "_started", "_x1", "_x2", "_e1", "_w1", "_w2", "_fe", "_fe_d",
                 "_fa", "_fa_d", "_fb", "_fb_d", "_lpf", "_last")

    def __init__(self, params: SmoParams = SmoParams(), eps: EpsParams = EpsParams()) -> None:
        self.params = params
        self.eps = eps
        self.design = design_smo(eps.damping / eps.inertia, gains=params.gains, q=params.q,
                                 dw_guess=params.dw_guess, rho=params.rho)
        self._a = eps.damping / eps.inertia
        self._j = eps.inertia
        self._inv_j = 1.0 / eps.inertia
        self._l1, self._l2 = (float(v) for v in self.design.L)
        col = self.design.P_inv[:, 0]
        self._c1, self._c2 = float(params.rho * col[0]), float(params.rho * col[1])
        self._tau = params.filter_tau
        self._dt = -1.0
        self.reset()

    def reset(self) -> None:
        self._started = False
        self._x1 = self._x2 = self._e1 = self._w1 = self._w2 = 0.0
        self._fe = self._fe_d = self._fa = self._fa_d = self._fb = self._fb_d = self._lpf = 0.0
        self._last = SmoResult(0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0)

    def boundary_layer(self, dt: float) -> float:
        """phi used at this dt: the parameter, or rho p1 dt / BOUNDARY_LAYER_STEP_GAIN."""
        if self.params.boundary_layer is not None:
            return self.params.boundary_layer
        return self._c1 * dt / BOUNDARY_LAYER_STEP_GAIN

    def _discretise(self, dt: float) -> bool:
        """Cache the ZOH constants for dt; False when dt is too small for a usable layer."""
        phi = self.boundary_layer(dt)
        if not (phi > 0.0 and isfinite(1.0 / phi)):
            return False
        a = self._a
        e = math.exp(-a * dt)
        f12 = (1.0 - e) / a                # Phi12 = Gamma22 of exp(A dt); Phi22 = e
        g12 = (dt - f12) / a               # Gamma12 = integral of Phi12
        w = 1.0 / self._tau                # F(s): f'' = w^2 (v - f) - 2 w f', ZOH on v
        ef = math.exp(-w * dt)
        self._k = (f12, e, g12, ef * dt, ef * (1.0 - w * dt), 1.0 - ef * (1.0 + w * dt), w * w * dt * ef,
                   1.0 - ef,               # the seed's first-order LPF, same tau
                   1.0 / phi, self._inv_j, self._c1, self._c2, self._l1, self._l2, a, 2.0 * self._tau, w * w)
        self._dt = dt
        return True

    def step(self, dt: float, theta: float, torque: float) -> SmoResult:
        if not (dt > 0.0 and isfinite(dt + theta + torque)):
            return self._last._replace(valid=False)
        if dt != self._dt and not self._discretise(dt):
            return self._last._replace(valid=False)
        f12, f22, g12, p12, p22, q1, q2, alpha, phi_inv, inv_j, c1, c2, l1, l2, a, two_tau, inv_tau2 = self._k
        fe, fe_d, fa, fa_d, fb, fb_d = self._fe, self._fe_d, self._fa, self._fa_d, self._fb, self._fb_d
        if self._started:
            # propagate xh over the elapsed interval with u and the injection w held (ZOH)
            w1, w2, x2 = self._w1, self._w2, self._x2
            acc = torque * inv_j + w2
            x1 = self._x1 + f12 * x2 + dt * w1 + g12 * acc
            x2 = f22 * x2 + f12 * acc
            # the three F(s) filters on e1, w1, w2 (state f, f'), shift-invariant ZOH form
            u = self._e1 - fe
            fe, fe_d = fe + p12 * fe_d + q1 * u, p22 * fe_d + q2 * u
            u = w1 - fa
            fa, fa_d = fa + p12 * fa_d + q1 * u, p22 * fa_d + q2 * u
            u = w2 - fb
            fb, fb_d = fb + p12 * fb_d + q1 * u, p22 * fb_d + q2 * u
        else:
            x1, x2 = theta, 0.0
        e_y = theta - x1
        z = e_y * phi_inv
        z = 1.0 if z > 1.0 else (-1.0 if z < -1.0 else z)
        s1, s2 = c1 * z, c2 * z
        w1 = l1 * e_y + s1
        w2 = l2 * e_y + s2
        e2 = fe_d + fa                                       # F[e1' + w1]
        fe_dd = (e_y - fe - two_tau * fe_d) * inv_tau2       # s^2 F e1 with the current e1
        dw2 = fe_dd + a * fe_d + fa_d + a * fa + fb          # F[(s + a)(e1' + w1) + w2]
        lpf = self._lpf + alpha * (s2 - self._lpf)
        # absurd but finite inputs can overflow: then keep the old state (one check covers all)
        if not isfinite(x1 + x2 + w1 + w2 + fe + fe_d + fa + fa_d + fb + fb_d + dw2 + lpf):
            return self._last._replace(valid=False)
        self._started = True
        self._x1, self._x2, self._e1, self._w1, self._w2 = x1, x2, e_y, w1, w2
        self._fe, self._fe_d, self._fa, self._fa_d, self._fb, self._fb_d = fe, fe_d, fa, fa_d, fb, fb_d
        self._lpf = lpf
        j = self._j
        self._last = new_tuple(SmoResult, (x1 + fe, x2 + e2, -j * dw2, True, s1, s2, -j * lpf, e_y))
        return self._last
