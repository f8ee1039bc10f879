"""Extended Kalman Filter of one robot, built on filterpy's ``ExtendedKalmanFilter``.

filterpy's class propagates the state linearly (``F x + B u``); here
``predict_x`` is overridden with the nonlinear unicycle ``f`` and ``F`` is set to
its Jacobian at the current estimate before each prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from fdi.agents import model
from fdi.base.path import Array
from fdi.base.scenario import EkfTuning

__all__ = ["EkfStep", "UnicycleEkf"]


@dataclass(frozen=True, slots=True)
class EkfStep:
    """Everything one filter step produced, kept visible for the residuals."""

    x_prior: Array
    P_prior: Array
    x_post: Array
    P_post: Array
    innovation: Array | None
    S: Array | None
    nis: float


class UnicycleEkf(ExtendedKalmanFilter):  # type: ignore[misc]
    """EKF for the unicycle with position measurements."""

    def __init__(self, x0: Array, tuning: EkfTuning, te: float) -> None:
        super().__init__(dim_x=4, dim_z=2)
        self.te = te
        self.x = np.asarray(x0, dtype=float).reshape(4, 1).copy()
        self.P = np.eye(4) * tuning.p0
        self.Q = np.eye(4) * tuning.q
        self.R = np.eye(2) * tuning.r
        self._started = False

    def predict_x(self, u: Array = 0) -> None:  # type: ignore[assignment]
        """Propagate the estimate through the nonlinear model ``f``."""
        self.x = model.f(0.0, self.x[:, 0], np.asarray(u, dtype=float), self.te).reshape(4, 1)

    def step(self, z: Array | None, u_prev: Array) -> EkfStep:
        """Predict with the previous input, then correct with ``z`` (if any).

        The very first call only corrects: the filter starts at the initial state.
        """
        if self._started:
            self.F = model.jacobian_f(self.x[:, 0], self.te)
            self.predict(u=u_prev)
        self._started = True
        x_prior = self.x[:, 0].copy()
        P_prior = self.P.copy()
        if z is None:
            return EkfStep(x_prior, P_prior, x_prior, P_prior, None, None, float("nan"))
        self.update(z.reshape(2, 1), HJacobian=model.jacobian_h, Hx=_hx)
        nu = self.y[:, 0].copy()
        S = self.S.copy()
        nis = float(nu @ self.SI @ nu)
        return EkfStep(x_prior, P_prior, self.x[:, 0].copy(), self.P.copy(), nu, S, nis)


def _hx(x: Array) -> Array:
    return model.h(x[:, 0]).reshape(2, 1)
