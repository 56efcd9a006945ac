"""Speed-scheduled RLS estimate of the road-wheel angle -> curvature transfer function (5.3.1).

Per speed bin, the RLS of ``rls.py`` (lambda = 0.98, the seed's value) estimates

    rho/delta = (b1 z + b2)/(z^2 + a1 z + a2)                          (5.69)
    rho(k) = [-rho(k-1), -rho(k-2), delta(k-1), delta(k-2)] . [a1, a2, b1, b2]   (5.70)

with rho = psi'/v the curvature the car actually drives and delta the road-wheel
angle, one sample per ``sample_time``.  The seed lists four regressors, then five
(with a constant 1) and uses I_3 (erratum 4): here the dimension follows the
regressor, n = 4, or n = 5 with ``bias=True`` (a constant curvature offset c,
e.g. a yaw-rate sensor offset over v, that is excluded from the feedforward).

The regressor history is one time series shared by all bins; each sample
updates the bin of the current speed only, and only when the steering input is
exciting (|delta(k-1)| or |delta(k-2)| >= ``min_input``), so straight driving
does not make a bin forget what it learned.  A bin is trusted once it has had
``min_samples`` exciting updates and its model is usable: stable poles and a
positive, finite DC gain G(1) = (b1 + b2)/(1 + a1 + a2).

Feedforward (`steer_for`): the steady-state inverse delta = kappa/G(1), plus an
optional first-order dynamic correction tau_ff*kappa' (docs/derivations/rls.md):

    tau_ff = T*((2 + a1)/(1 + a1 + a2) - b1/(b1 + b2))

used only when the zero -b2/b1 lies inside the unit circle.  1/G(1) and tau_ff
are interpolated linearly in v^2 between neighbouring trusted bins (exact for
the bicycle model, whose 1/G = L + K_us*v^2), each bin placed at the mean speed
of its updates.

Added to the seed's estimator, because with lambda = 0.98 at 100 Hz (poles near
z = 1, memory 0.5 s) yaw-rate noise biases G(1) by 5-40 %: the same Butterworth-2
prefilter on rho and delta (leaves the transfer function unchanged), regression
on scaled signals (rho/curvature_scale, delta/angle_scale, so P0 and the trace
bound are sensibly sized), and, once a bin is trusted, an exponential average of
its 1/G(1) and tau_ff (``table_smoothing``) that the feedforward uses.  The
excitation gate acts on the prefiltered delta.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from scipy import signal

from ..numeric import FrozenParams, isfinite
from .rls import RecursiveLeastSquares, RlsParams


def _default_edges() -> tuple[float, ...]:
    return tuple(5.0 + 2.5 * i for i in range(15))


@dataclass(frozen=True)
class CurvatureTfParams(FrozenParams):
    speed_edges: tuple[float, ...] = field(default_factory=_default_edges)  # m/s, bin i = [edges[i], edges[i+1])
    sample_time: float = 0.01             # s, T of the discrete model (5.69)
    dt_tolerance: float = 0.25            # steps with |dt - T| > tolerance*T are refused and restart the history
    forgetting: float = 0.98              # lambda_rlse (5.3.1)
    bias: bool = False                    # estimate a constant curvature offset (5th regressor)
    curvature_scale: float = 1.0e-3       # 1/m, rho is regressed as rho/curvature_scale
    angle_scale: float = 1.0e-2           # rad, delta is regressed as delta/angle_scale (scaling keeps P well sized)
    initial_covariance: float = 1.0e3
    max_trace_factor: float = 100.0
    prefilter_hz: float = 2.5             # Butterworth-2 low-pass applied to both rho and delta (0 = off)
    table_smoothing: float = 0.005        # per-update weight of the averaged 1/G(1) and tau_ff of a trusted bin
    min_input: float = 0.002              # rad road wheel: smaller inputs do not update a bin
    min_samples: int = 300                # exciting updates before a bin is trusted
    max_extrapolation: float = 1.25       # m/s: steer_for uses a single bin at most this far from its speed
    max_interpolation_gap: float = 7.5    # m/s: two trusted bins farther apart are not interpolated
    dynamic_correction: bool = True       # add tau_ff*kappa_rate when the zero is inside the unit circle

    def __post_init__(self) -> None:
        e = self.speed_edges
        if len(e) < 2 or not all(isfinite(x) for x in e) or e[0] <= 0.0 or any(b <= a for a, b in zip(e, e[1:])):
            raise ValueError(f"curvature_tf.speed_edges must be >= 2 increasing positive speeds, got {e!r}")
        for name in ("sample_time", "dt_tolerance", "curvature_scale", "angle_scale", "initial_covariance", "max_extrapolation", "max_interpolation_gap"):
            value = getattr(self, name)
            if not (isfinite(value) and value > 0.0):
                raise ValueError(f"curvature_tf.{name} must be > 0, got {value!r}")
        if not (isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ValueError(f"curvature_tf.forgetting must be in (0, 1], got {self.forgetting!r}")
        if not (isfinite(self.max_trace_factor) and self.max_trace_factor >= 1.0):
            raise ValueError(f"curvature_tf.max_trace_factor must be >= 1, got {self.max_trace_factor!r}")
        if not (isfinite(self.prefilter_hz) and 0.0 <= self.prefilter_hz < 0.5 / self.sample_time):
            raise ValueError(f"curvature_tf.prefilter_hz must be in [0, Nyquist), got {self.prefilter_hz!r}")
        if not (isfinite(self.table_smoothing) and 0.0 < self.table_smoothing <= 1.0):
            raise ValueError(f"curvature_tf.table_smoothing must be in (0, 1], got {self.table_smoothing!r}")
        if not (isfinite(self.min_input) and self.min_input >= 0.0):
            raise ValueError(f"curvature_tf.min_input must be >= 0, got {self.min_input!r}")
        if not (isinstance(self.min_samples, int) and self.min_samples >= 1):
            raise ValueError(f"curvature_tf.min_samples must be an integer >= 1, got {self.min_samples!r}")

    @property
    def n(self) -> int:
        return 5 if self.bias else 4


class CurvatureTfStep(NamedTuple):
    valid: bool          # False: sample refused (non-finite, dt off, speed <= 0); history restarted
    bin: int             # index of the bin updated, -1 when none was
    error: float         # a-priori curvature prediction error of that bin, 1/m (NaN when none)
    trusted: bool        # that bin is trusted after the update


class BinModel(NamedTuple):
    """One bin's identified model in the terms of (5.69)."""

    a1: float
    a2: float
    b1: float
    b2: float
    offset: float        # constant curvature offset c (0 without bias)
    dc_gain: float       # G(1) = (b1 + b2)/(1 + a1 + a2), (1/m)/rad
    tau_ff: float        # s, first-order feedforward lead (NaN when the zero is outside the unit circle)
    stable: bool


def bin_model(theta, sample_time: float, curvature_scale: float = 1.0, angle_scale: float = 1.0) -> BinModel:
    """The physical model of scaled RLS parameters theta = [a1, a2, b1', b2'(, c')].

    b = b'*curvature_scale/angle_scale, c = c'*curvature_scale (scales 1: theta is physical).
    """
    g = curvature_scale / angle_scale
    a1, a2, b1, b2 = theta[0], theta[1], theta[2] * g, theta[3] * g
    offset = theta[4] * curvature_scale if len(theta) > 4 else 0.0
    den, num = 1.0 + a1 + a2, b1 + b2
    gain = num / den if den != 0.0 else math.nan
    # z^2 + a1 z + a2 has both roots inside the unit circle iff |a2| < 1 and |a1| < 1 + a2 (Jury)
    stable = abs(a2) < 1.0 and abs(a1) < 1.0 + a2
    min_phase = b1 != 0.0 and abs(b2) < abs(b1)
    tau = sample_time * ((2.0 + a1) / den - b1 / num) if (min_phase and den != 0.0 and num != 0.0) else math.nan
    return BinModel(a1, a2, b1, b2, offset, gain, tau, stable)


class CurvatureTransferEstimator:
    """Speed-scheduled table of (5.69) models and the curvature feedforward built on it."""

    def __init__(self, params: CurvatureTfParams = CurvatureTfParams()) -> None:
        self.params = params
        rp = RlsParams(
            params.n,
            forgetting=params.forgetting,
            initial_covariance=params.initial_covariance,
            max_trace_factor=params.max_trace_factor,
        )
        self._edges = params.speed_edges
        nb = len(self._edges) - 1
        self._bins = [RecursiveLeastSquares(rp) for _ in range(nb)]
        self._v_mean = [0.0] * nb
        self._inv_gain = [math.nan] * nb
        self._tau = [math.nan] * nb
        self._trusted = [False] * nb
        self._inv_ys = 1.0 / params.curvature_scale
        self._inv_us = 1.0 / params.angle_scale
        self._min_u = params.min_input / params.angle_scale
        self._lo = 1.0 - params.dt_tolerance
        self._hi = 1.0 + params.dt_tolerance
        if params.prefilter_hz > 0.0:
            b, a = signal.butter(2, 2.0 * params.prefilter_hz * params.sample_time)
            self._fb = (float(b[0]), float(b[1]), float(b[2]))
            self._fa = (float(a[1]), float(a[2]))
        else:
            self._fb, self._fa = (1.0, 0.0, 0.0), (0.0, 0.0)
        self.reset()

    def reset(self) -> None:
        """Forget the table and the history."""
        for r in self._bins:
            r.reset()
        nb = len(self._bins)
        self._v_mean[:] = [0.0] * nb
        self._inv_gain[:] = [math.nan] * nb
        self._tau[:] = [math.nan] * nb
        self._trusted[:] = [False] * nb
        self.restart()

    def restart(self) -> None:
        """Forget the regressor history and prefilter state only (after a gap); the table is kept."""
        self._hist = 0
        self._y1 = self._y2 = self._u1 = self._u2 = 0.0
        self._fy = [0.0, 0.0]
        self._fu = [0.0, 0.0]

    def _filter(self, z: list, x: float) -> float:
        """Direct form II transposed biquad; the first sample after restart starts it in steady state."""
        (b0, b1, b2), (a1, a2) = self._fb, self._fa
        if self._hist == 0:
            z[1] = (b2 - a2) * x
            z[0] = (b1 - a1) * x + z[1]
        y = b0 * x + z[0]
        z[0] = b1 * x - a1 * y + z[1]
        z[1] = b2 * x - a2 * y
        return y

    def bin_index(self, v: float) -> int:
        e = self._edges
        if not (e[0] <= v < e[-1]):
            return -1
        lo, hi = 0, len(e) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if v >= e[mid]:
                lo = mid
            else:
                hi = mid
        return lo

    def step(self, dt: float, v: float, yaw_rate: float, delta: float) -> CurvatureTfStep:
        """One 100 Hz sample: speed v [m/s], yaw rate [rad/s], road-wheel angle delta [rad]."""
        p = self.params
        T = p.sample_time
        if not (isfinite(dt) and isfinite(v) and isfinite(yaw_rate) and isfinite(delta)
                and self._lo * T <= dt <= self._hi * T and v > 0.0):
            self.restart()
            return CurvatureTfStep(False, -1, math.nan, False)
        rho = self._filter(self._fy, yaw_rate / v * self._inv_ys)
        u = self._filter(self._fu, delta * self._inv_us)
        k = -1
        error = math.nan
        trusted = False
        if self._hist >= 2:
            u1, u2 = self._u1, self._u2
            k = self.bin_index(v)
            if k >= 0 and (abs(u1) >= self._min_u or abs(u2) >= self._min_u):
                r = self._bins[k]
                phi = (-self._y1, -self._y2, u1, u2, 1.0) if p.bias else (-self._y1, -self._y2, u1, u2)
                res = r.step(phi, rho)
                error = res.error * p.curvature_scale
                if res.valid:
                    trusted = self._update_table(k, v, r)
            else:
                k = -1
        self._y2, self._y1 = self._y1, rho
        self._u2, self._u1 = self._u1, u
        if self._hist < 2:
            self._hist += 1
        return CurvatureTfStep(True, k, error, trusted)

    def _update_table(self, k: int, v: float, r: RecursiveLeastSquares) -> bool:
        """Average the bin's speed, 1/G(1) and tau_ff over its usable updates; return whether it is trusted."""
        p = self.params
        w = max(1.0 - p.forgetting, 1.0 / r.count)
        self._v_mean[k] += w * (v - self._v_mean[k])
        m = self.model(k)
        if not (m.stable and isfinite(m.dc_gain) and m.dc_gain > 0.0):
            self._trusted[k] = False
            return False
        inv_gain = 1.0 / m.dc_gain
        if r.count > p.min_samples and isfinite(self._inv_gain[k]):
            a = p.table_smoothing
            self._inv_gain[k] += a * (inv_gain - self._inv_gain[k])
            tau = self._tau[k]
            self._tau[k] = tau + a * (m.tau_ff - tau) if isfinite(tau) and isfinite(m.tau_ff) else m.tau_ff
        else:
            self._inv_gain[k], self._tau[k] = inv_gain, m.tau_ff
        self._trusted[k] = r.count >= p.min_samples
        return self._trusted[k]

    def model(self, k: int) -> BinModel:
        """Bin k's current (instantaneous) RLS model."""
        p = self.params
        return bin_model(self._bins[k].theta, p.sample_time, p.curvature_scale, p.angle_scale)

    def trusted(self, k: int) -> bool:
        return self._trusted[k]

    def bin_speed(self, k: int) -> float:
        """Mean speed of the updates of bin k (exponentially weighted with lambda)."""
        return self._v_mean[k]

    def dc_gain(self, k: int) -> float:
        """Bin k's table steady-state gain rho/delta (averaged over updates), (1/m)/rad; NaN before any."""
        return 1.0 / self._inv_gain[k]

    def steer_for(self, kappa: float, kappa_rate: float, v: float) -> float:
        """Road-wheel angle [rad] that the table says holds curvature kappa [1/m] (+ lead on kappa_rate) at v; NaN if no trusted bin near v."""
        if not (isfinite(kappa) and isfinite(kappa_rate) and isfinite(v)):
            return math.nan
        below = above = -1
        for k, ok in enumerate(self._trusted):
            if ok:
                vk = self._v_mean[k]
                if vk <= v and (below < 0 or vk > self._v_mean[below]):
                    below = k
                if vk >= v and (above < 0 or vk < self._v_mean[above]):
                    above = k
        p = self.params
        if below >= 0 and above >= 0 and self._v_mean[above] - self._v_mean[below] <= p.max_interpolation_gap:
            vb2, va2 = self._v_mean[below] ** 2, self._v_mean[above] ** 2
            w = (v * v - vb2) / (va2 - vb2) if va2 > vb2 else 0.0
            inv_gain = (1.0 - w) * self._inv_gain[below] + w * self._inv_gain[above]
            tau = (1.0 - w) * self._tau[below] + w * self._tau[above]
        else:
            near = [k for k in (below, above) if k >= 0 and abs(self._v_mean[k] - v) <= p.max_extrapolation]
            if not near:
                return math.nan
            k = min(near, key=lambda k: abs(self._v_mean[k] - v))
            inv_gain, tau = self._inv_gain[k], self._tau[k]
        delta = kappa * inv_gain
        if p.dynamic_correction and isfinite(tau):
            delta += tau * kappa_rate * inv_gain
        return delta

    def to_dict(self) -> dict:
        """The table as plain data (lists, floats, ints, bools) for a TOML/JSON parameter file."""
        p = self.params
        bins = []
        for k, r in enumerate(self._bins):
            bins.append({
                "v_lo": self._edges[k],
                "v_hi": self._edges[k + 1],
                "v_mean": self._v_mean[k],
                "inv_gain": self._inv_gain[k],
                "tau_ff": self._tau[k],
                "theta": list(r.theta),
                "covariance": [list(row) for row in r.covariance],
                "count": r.count,
                "trusted": self._trusted[k],
            })
        return {
            "format": "curvature_tf/1",
            "sample_time": p.sample_time,
            "bias": p.bias,
            "curvature_scale": p.curvature_scale,
            "angle_scale": p.angle_scale,
            "bins": bins,
        }

    def load_dict(self, data: dict) -> None:
        """Restore a table written by to_dict (same bins, sample time, bias and scales); ValueError otherwise."""
        p = self.params
        if data.get("format") != "curvature_tf/1":
            raise ValueError("curvature_tf table: unknown format")
        same = (data.get("sample_time"), data.get("bias"), data.get("curvature_scale"), data.get("angle_scale"))
        if same != (p.sample_time, p.bias, p.curvature_scale, p.angle_scale):
            raise ValueError("curvature_tf table: sample_time, bias or scales differ from the parameters")
        bins = data.get("bins", [])
        if len(bins) != len(self._bins) or any(
            (b["v_lo"], b["v_hi"]) != (self._edges[k], self._edges[k + 1]) for k, b in enumerate(bins)
        ):
            raise ValueError("curvature_tf table: speed bins differ from the parameters")
        for k, b in enumerate(bins):
            self._bins[k].load(b["theta"], b["covariance"], int(b["count"]))
            v_mean, inv_gain, tau = float(b["v_mean"]), float(b["inv_gain"]), float(b["tau_ff"])
            ok = bool(b["trusted"]) and self._bins[k].count >= p.min_samples
            if ok and not (isfinite(v_mean) and isfinite(inv_gain) and inv_gain > 0.0):
                raise ValueError(f"curvature_tf table: bin {k} is trusted but its v_mean or inv_gain is not usable")
            self._v_mean[k], self._inv_gain[k], self._tau[k], self._trusted[k] = v_mean, inv_gain, tau, ok
        self.restart()
