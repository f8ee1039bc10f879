"""A vector autoregression by least squares: the whitening filter of ``fdi.diagnoser.glr`` and of the bound.

``e_t = sum_i A_i e_{t-i} + w_t`` over many runs at once; the one-step prediction
errors ``w`` are what a matched filter sees once the residuals' own correlation is
taken out. The ``glr`` test (``fdi.diagnoser.glr``) fits one per robot at
calibration; the bound (``fdi.experiments.bound``) one over a fleet's channels.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["fit_var"]

Array = NDArray[np.float64]


def fit_var(e: Array, order: int) -> tuple[Array, Array]:
    """``A_1 .. A_order`` ``(order, d, d)`` and the prediction errors' covariance ``(d, d)`` of ``e``
    ``(runs, steps, d)``.

    Least squares over every run's steps, a run's first ``order`` steps only as the
    past of later ones. ``e`` is taken as it is: its mean (or the mean over runs at
    each step) is the caller's to take off.
    """
    _, steps, d = e.shape
    past = np.concatenate([e[:, order - i : steps - i] for i in range(1, order + 1)], axis=2).reshape(-1, order * d)
    now = e[:, order:].reshape(-1, d)
    coef, *_ = np.linalg.lstsq(past, now, rcond=None)  # (order * d, d)
    errors = now - past @ coef
    a: Array = coef.T.reshape(d, order, d).transpose(1, 0, 2)  # a[i] = A_{i+1}
    cov: Array = np.cov(errors, rowvar=False)
    return a, cov
