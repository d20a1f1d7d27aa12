"""The prior r(z) = N(0, I) on the robot: log density and the feasibility test, numpy + math only.

Feasibility (Alg. 1 line 5, "r(z) > eps"): a density threshold in 64 dimensions is not meaningful
(the density at the mode is (2 pi)^-32 ~ 1e-26), so the test is on the prior's tail probability
instead: ||z||^2 under r is chi-square with L degrees of freedom, and z is feasible when
P(chi2_L >= ||z||^2) > eps, i.e. z is no more atypical than a fraction eps of prior samples.
"""

from __future__ import annotations

import math

import numpy as np

_MAX_ITER = 1000
_TINY = 1e-300


def _gammainc_series(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) by its power series (good for x < a + 1)."""
    term = total = 1.0 / a
    n = a
    for _ in range(_MAX_ITER):
        n += 1.0
        term *= x / n
        total += term
        if abs(term) < abs(total) * 1e-16:
            break
    return total * math.exp(-x + a * math.log(x) - math.lgamma(a))


def _gammaincc_fraction(a: float, x: float) -> float:
    """Regularised upper incomplete gamma Q(a, x) by Lentz's continued fraction (x >= a + 1)."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_ITER):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h * math.exp(-x + a * math.log(x) - math.lgamma(a))


def gammaincc(a: float, x: float) -> float:
    """Q(a, x) = Gamma(a, x) / Gamma(a), a > 0, x >= 0."""
    if x <= 0.0:
        return 1.0
    if x < a + 1.0:
        return 1.0 - _gammainc_series(a, x)
    return _gammaincc_fraction(a, x)


def chi2_sf(x, dof: int):
    """Survival function P(chi2_dof >= x), elementwise over an array or a scalar."""
    values = np.asarray(x, np.float64)
    out = np.array([gammaincc(dof / 2.0, float(v) / 2.0) for v in values.ravel()])
    return out.reshape(values.shape) if values.shape else float(out[0])


def prior_logpdf(z) -> np.ndarray:
    """log N(z | 0, I). z: [..., L] -> [...]."""
    z = np.asarray(z, np.float64)
    dim = z.shape[-1]
    return -0.5 * (np.sum(z * z, axis=-1) + dim * math.log(2 * math.pi))


def feasible(z, eps: float) -> np.ndarray:
    """The goal-feasibility test: P(chi2_L >= ||z||^2) > eps. z: [..., L] -> bool [...]."""
    z = np.asarray(z, np.float64)
    return np.asarray(chi2_sf(np.sum(z * z, axis=-1), z.shape[-1])) > eps
