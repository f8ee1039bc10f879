"""Chi-square quantiles for even degrees of freedom, exactly, without scipy.

Notes
-----
For ``2n`` degrees of freedom the survival function has the closed form
``Q(x) = exp(-x/2) sum_{i<n} (x/2)^i / i!`` (a Poisson tail), which is monotone,
so the quantile is found by bisection to machine precision.
"""

from __future__ import annotations

import math


def survival(x: float, dof: int) -> float:
    """``P(X > x)`` for ``X ~ chi2(dof)``, ``dof`` even and positive."""
    if dof <= 0 or dof % 2:
        raise ValueError(f"dof: expected an even integer > 0, got {dof}")
    if x <= 0.0:
        return 1.0
    half = x / 2.0
    term = math.exp(-half)
    total = term
    for i in range(1, dof // 2):
        term *= half / i
        total += term
    return min(1.0, total)


def quantile(p: float, dof: int) -> float:
    """The ``x`` with ``P(X <= x) = p`` for ``X ~ chi2(dof)``, ``dof`` even."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p: expected 0 < p < 1, got {p}")
    lo, hi = 0.0, float(dof) + 10.0
    while survival(hi, dof) > 1.0 - p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if survival(mid, dof) > 1.0 - p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)
