"""The two residual families a robot computes every step.

1. Reference residual ``r = X_hat - X_ref`` (``X_ref`` the nominal state on the
   desired path plus the formation offset; theta wrapped). It propagates: it fires
   at the faulty robot and at every robot downstream of it.
2. Innovation ``nu = z - C X_prior`` with covariance ``S`` and
   ``NIS = nu^T S^-1 nu``. It is local: it fires where the sensor is faulty.
"""

from __future__ import annotations

import math

from fdi.agents.ekf import EkfStep
from fdi.agents.timing import StepTiming
from fdi.base.path import Array
from fdi.plants.unicycle import wrap_angle
from fdi.protocol.messages import Residual, Vec2, Vec4


def vec4(a: Array) -> Vec4:
    """A 4-vector as the tuple a message carries."""
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


def state_error(x_hat: Array, x_other: Array) -> Vec4:
    """``x_hat - x_other`` with the heading difference wrapped to ``(-pi, pi]``."""
    d = x_hat - x_other
    return (float(d[0]), float(d[1]), wrap_angle(float(d[2])), float(d[3]))


def residual(
    robot: str,
    k: int,
    t: float,
    est: EkfStep,
    x_nominal: Array,
    x_true: Array,
    timing: StepTiming,
    x_hat: Array | None = None,
    u: Vec2 = (math.nan, math.nan),
) -> Residual:
    """Both residual families for one step; ``x_true`` only feeds ``truth_err``, ``timing`` and the command ``u``
    the robot made (its state's) are copied.

    ``x_hat`` is the estimate the robot steers by, where it is not ``est``'s (a fault accommodated,
    ``fdi.agents.accommodation``): the reference residual and ``truth_err`` are its, the innovation ``est``'s.
    """
    x_post = est.x_post if x_hat is None else x_hat
    if est.innovation is None:
        innov: Vec2 = (math.nan, math.nan)
    else:
        innov = (float(est.innovation[0]), float(est.innovation[1]))
    return Residual(
        robot=robot,
        k=k,
        t=t,
        ref=state_error(x_post, x_nominal),
        innov=innov,
        nis=est.nis,
        measured=est.innovation is not None,
        truth_err=state_error(x_post, x_true),
        age=timing.age,
        stale=timing.stale,
        age_ms=timing.age_ms,
        lag_ms=timing.lag_ms,
        u=u,
    )


__all__ = ["residual", "state_error", "vec4"]
