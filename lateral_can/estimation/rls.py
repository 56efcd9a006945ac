"""Recursive least squares with exponential forgetting (eqs. 3.3-3.7, 5.70).

Model y(k) = alpha^T phi(k) + e(k) (3.3).  One update, with P(k-1) = P and
alpha_hat(k-1) = a:

    e(k)     = y(k) - a^T phi(k)                       (3.4, corrected: the seed writes phi(k-1);
                                                        the a-priori error uses the current regressor)
    K(k)     = P phi / (lambda + phi^T P phi)          (3.5, corrected: the seed writes 1 + ...,
                                                        which is the lambda = 1 case only)
    P(k)     = (P - K phi^T P) / lambda                (3.6)
    alpha(k) = a + K e                                 (3.7)

Safeguards for real data (not in the seed):

- Covariance bound: with lambda < 1 and no excitation P grows as P/lambda^k
  ("wind-up").  When trace(P) exceeds ``max_trace_factor * trace(P0)`` it is scaled
  back to that bound (its shape, i.e. which directions are informed, is kept).
- Symmetry: only the upper triangle is computed and mirrored, so P stays exactly
  symmetric; a non-positive or non-finite diagonal resets P to P0.
- Refusal: a non-finite or wrong-length regressor or measurement, or a
  non-positive denominator, returns ``valid=False`` and leaves the state untouched.

Plain Python lists (flat, row-major P): for n <= 5 this is faster than numpy,
whose per-call overhead dominates at this size (see docs/derivations/rls.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from ..numeric import FrozenParams, isfinite


@dataclass(frozen=True)
class RlsParams(FrozenParams):
    n: int                                  # number of parameters
    forgetting: float = 1.0                 # lambda in (0, 1]; 1 = no forgetting
    initial_covariance: float = 1.0e3       # P0 = initial_covariance * I
    max_trace_factor: float = 10.0          # trace(P) <= max_trace_factor * n * initial_covariance
    initial: tuple[float, ...] = ()         # alpha_hat(0); empty = zeros

    def __post_init__(self) -> None:
        if not (isinstance(self.n, int) and self.n >= 1):
            raise ValueError(f"rls.n must be an integer >= 1, got {self.n!r}")
        if not (isfinite(self.forgetting) and 0.0 < self.forgetting <= 1.0):
            raise ValueError(f"rls.forgetting must be in (0, 1], got {self.forgetting!r}")
        if not (isfinite(self.initial_covariance) and self.initial_covariance > 0.0):
            raise ValueError(f"rls.initial_covariance must be > 0, got {self.initial_covariance!r}")
        if not (isfinite(self.max_trace_factor) and self.max_trace_factor >= 1.0):
            raise ValueError(f"rls.max_trace_factor must be >= 1, got {self.max_trace_factor!r}")
        if self.initial and (len(self.initial) != self.n or not all(isfinite(x) for x in self.initial)):
            raise ValueError(f"rls.initial must hold {self.n} finite numbers, got {self.initial!r}")


class RlsResult(NamedTuple):
    error: float     # a-priori error e(k) = y - alpha_hat(k-1)^T phi(k) (NaN when refused)
    valid: bool      # False: sample refused, state untouched
    trace: float     # trace(P(k)) after the update
    bounded: bool    # True when the covariance bound (or a reset) was applied at this update


class RecursiveLeastSquares:
    """RLS estimator of alpha in y = alpha^T phi; see the module docstring."""

    def __init__(self, params: RlsParams) -> None:
        self.params = params
        n = params.n
        self._n = n
        self._lam_inv = 1.0 / params.forgetting
        self._max_trace = params.max_trace_factor * n * params.initial_covariance
        self._diag = tuple(i * n + i for i in range(n))
        self._pphi = [0.0] * n
        self._scratch = [0.0] * (n * n)
        self._theta = [0.0] * n
        self._p = [0.0] * (n * n)
        self.reset()

    def reset(self) -> None:
        """alpha_hat = initial (or 0), P = P0, update count 0."""
        n = self._n
        self._theta[:] = list(self.params.initial) if self.params.initial else [0.0] * n
        self._reset_covariance()
        self.count = 0

    def _reset_covariance(self) -> None:
        p = self._p
        for i in range(len(p)):
            p[i] = 0.0
        for i in self._diag:
            p[i] = self.params.initial_covariance

    @property
    def theta(self) -> tuple[float, ...]:
        """Current estimate alpha_hat."""
        return tuple(self._theta)

    @property
    def covariance(self) -> tuple[tuple[float, ...], ...]:
        n = self._n
        return tuple(tuple(self._p[i * n:(i + 1) * n]) for i in range(n))

    @property
    def trace(self) -> float:
        p = self._p
        return math.fsum(p[i] for i in self._diag)

    def variance(self, i: int) -> float:
        """P[i][i]: alpha_hat[i]'s variance over the noise variance (no copy of P)."""
        return self._p[self._diag[i]]

    def estimate(self, i: int) -> float:
        """alpha_hat[i] (no copy of the estimate)."""
        return self._theta[i]

    def load(self, theta: Sequence[float], covariance: Sequence[Sequence[float]], count: int = 0) -> None:
        """Restore a saved state (e.g. from a parameter file); ValueError on a malformed one."""
        n = self._n
        flat = [float(x) for row in covariance for x in row]
        th = [float(x) for x in theta]
        if len(th) != n or len(flat) != n * n or len(covariance) != n:
            raise ValueError(f"rls state must be {n} parameters and an {n}x{n} covariance")
        if not all(isfinite(x) for x in th + flat) or any(flat[i] <= 0.0 for i in self._diag):
            raise ValueError("rls state must be finite with a positive covariance diagonal")
        for i in range(n):
            for j in range(i + 1, n):
                flat[i * n + j] = flat[j * n + i] = 0.5 * (flat[i * n + j] + flat[j * n + i])
        self._theta[:] = th
        self._p[:] = flat
        self.count = int(count)

    def predict(self, phi: Sequence[float]) -> float:
        """alpha_hat^T phi."""
        th = self._theta
        return math.fsum(th[i] * phi[i] for i in range(self._n))

    def step(self, phi: Sequence[float], y: float) -> RlsResult:
        """One RLS update (3.4)-(3.7) with the sample (phi(k), y(k)).  Never raises."""
        n = self._n
        if len(phi) != n or not isfinite(y):
            return RlsResult(math.nan, False, self.trace, False)
        th, p, pphi = self._theta, self._p, self._pphi
        yhat = 0.0
        s = 0.0
        for i in range(n):
            f = phi[i]
            if not isfinite(f):
                return RlsResult(math.nan, False, self.trace, False)
            yhat += th[i] * f
            row = i * n
            acc = 0.0
            for j in range(n):
                acc += p[row + j] * phi[j]
            pphi[i] = acc
            s += f * acc
        e = y - yhat
        s += self.params.forgetting
        if not (isfinite(e) and isfinite(s) and s > 0.0):
            return RlsResult(math.nan, False, self.trace, False)
        inv_s = 1.0 / s
        lam_inv = self._lam_inv
        q = self._scratch
        trace = 0.0
        positive = True
        for i in range(n):
            ki = pphi[i] * inv_s
            row = i * n
            for j in range(i, n):
                v = (p[row + j] - ki * pphi[j]) * lam_inv
                q[row + j] = v
                q[j * n + i] = v
            d = q[row + i]
            positive = positive and d > 0.0
            trace += d
        bounded = False
        if not (positive and isfinite(trace)):
            self._reset_covariance()
            q = self._p
            trace = self.trace
            bounded = True
        elif trace > self._max_trace:
            scale = self._max_trace / trace
            for i in range(n * n):
                q[i] *= scale
            trace = self._max_trace
            bounded = True
        ge = e * inv_s
        for i in range(n):
            th[i] += pphi[i] * ge
        if q is not p:
            self._p, self._scratch = q, p
        self.count += 1
        return RlsResult(e, True, trace, bounded)
