"""Extended Kalman Filter of one robot, built on filterpy's ``ExtendedKalmanFilter``.

filterpy's class propagates the state linearly (``F x + B u``); here
``predict_x`` is overridden with the nonlinear unicycle ``f`` and ``F`` is set to
its Jacobian at the current estimate before each prediction (filterpy's
``predict`` then propagates the covariance).

The correction is filterpy's ``update`` written out for this measurement: ``z``
is the position, ``H = C`` selects it and ``R`` is diagonal, so the innovation
covariance is 2 x 2 and inverted in closed form. filterpy's general ``update``
spends most of its time in scipy's ``inv`` and a ``deepcopy`` of ``z`` (41 of
the 66 us of a robot step, measured); the equations, the Joseph form of the
covariance update and the attributes it leaves (``y``, ``S``, ``SI``, ``K``,
``z``, ``x_post``, ``P_post``) are the same. The class is imported without
scipy (``fdi.agents.lean_filterpy``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fdi.agents.lean_filterpy import extended_kalman_filter
from fdi.base.path import Array
from fdi.base.scenario import EkfTuning
from fdi.plants import unicycle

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


ExtendedKalmanFilter = extended_kalman_filter()


class UnicycleEkf(ExtendedKalmanFilter):  # type: ignore[misc,valid-type]
    """EKF for the unicycle with position measurements."""

    def __init__(self, x0: Array, tuning: EkfTuning, te: float) -> None:
        super().__init__(dim_x=4, dim_z=2)
        self.te = te
        self.x = np.asarray(x0, dtype=float).reshape(4, 1).copy()
        self.P = np.eye(4) * tuning.p0
        self.Q = np.eye(4) * tuning.q
        self.R = np.eye(2) * tuning.r
        self._started = False

    @classmethod
    def resumed(cls, x: Array, P: Array, tuning: EkfTuning, te: float, started: bool = True) -> UnicycleEkf:
        """A filter at estimate ``x`` with covariance ``P`` (a robot host's, over arrays), which has stepped before
        (``started``: its next step predicts)."""
        f = cls(x, tuning, te)
        f.P = np.array(P, dtype=float)
        f._started = started
        return f

    def predict_x(self, u: Array = 0) -> None:  # type: ignore[assignment]
        """Propagate the estimate through the nonlinear model ``f``."""
        self.x = unicycle.f(0.0, self.x[:, 0], np.asarray(u, dtype=float), self.te).reshape(4, 1)

    def step(self, z: Array | None, u_prev: Array, age: float = 0.0) -> EkfStep:
        """Predict with the previous input, then correct with ``z`` (if any), taken ``age`` s before the step's time
        (a robot fdi does not simulate: :meth:`update_past`).

        The very first call only corrects: the filter starts at the initial state.
        """
        if self._started:
            self.F = unicycle.jacobian_f(self.x[:, 0], self.te)
            self.predict(u=u_prev)
        self._started = True
        x_prior = self.x[:, 0].copy()
        P_prior = self.P.copy()
        if z is None:
            return EkfStep(x_prior, P_prior, x_prior, P_prior, None, None, float("nan"))
        if age > 0.0:
            self.update_past(z, np.asarray(u_prev, dtype=float), age)
        else:
            self.update_position(z)
        nu = self.y[:, 0].copy()
        nis = float(nu @ self.SI @ nu)
        return EkfStep(x_prior, P_prior, self.x[:, 0].copy(), self.P.copy(), nu, self.S.copy(), nis)

    def step_one(self, z_c: float, c: int, u_prev: Array) -> EkfStep:
        """A step whose measurement is one position coordinate ``c`` only (the other sensor dropped)."""
        self.F = unicycle.jacobian_f(self.x[:, 0], self.te)
        self.predict(u=u_prev)
        x_prior, P_prior = self.x[:, 0].copy(), self.P.copy()
        P = self.P
        s = P[c, c] + self.R[c, c]
        K = P[:, c : c + 1] / s
        self.x = self.x + K * (z_c - self.x[c, 0])
        I_KH = self._I.copy()
        I_KH[:, c] -= K[:, 0]
        self.P = I_KH @ P @ I_KH.T + K @ K.T * self.R[c, c]
        return EkfStep(x_prior, P_prior, self.x[:, 0].copy(), self.P.copy(), None, None, float("nan"))

    def update_position(self, z: Array) -> None:
        """filterpy's ``update`` for ``z = C x + v``, ``v ~ N(0, R)``: the 2 x 2 innovation inverted in closed form.

        Notes
        -----
        ``S = C P C^T + R``, ``K = P C^T S^-1``, ``y = z - C x``, ``x += K y``,
        ``P = (I - K C) P (I - K C)^T + K R K^T`` (Joseph form, as filterpy).
        """
        P = self.P
        S = P[:2, :2] + self.R
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        SI = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        K = P[:, :2] @ SI
        y = z.reshape(2, 1) - self.x[:2]
        self.x = self.x + K @ y
        I_KH = self._I.copy()
        I_KH[:, :2] -= K
        self.P = I_KH @ P @ I_KH.T + K @ self.R @ K.T
        self.S, self.SI, self.K, self.y = S, SI, K, y
        self.z = z.reshape(2, 1).copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def update_past(self, z: Array, u: Array, age: float) -> None:
        """The update for a position taken ``age`` s before the step's time, the state moving with ``u``: the
        filter compares it with where its estimate was then (:func:`~fdi.plants.unicycle.h_past`).

        Notes
        -----
        ``H`` is :func:`~fdi.plants.unicycle.jacobian_h_past` at the prior; ``S = H P H^T + R``,
        ``K = P H^T S^-1``, ``y = z - h_past(x)``, Joseph form as :meth:`update_position`.
        The innovation is then the sensor's error at its own time, not the distance the
        robot moved since: a late measurement is no evidence of a fault.
        """
        P, x = self.P, self.x[:, 0]
        H = unicycle.jacobian_h_past(x, u, age)
        S = H @ P @ H.T + self.R
        det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
        SI = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
        K = P @ H.T @ SI
        y = z.reshape(2, 1) - unicycle.h_past(x, u, age).reshape(2, 1)
        self.x = self.x + K @ y
        I_KH = self._I - K @ H
        self.P = I_KH @ P @ I_KH.T + K @ self.R @ K.T
        self.S, self.SI, self.K, self.y = S, SI, K, y
        self.z = z.reshape(2, 1).copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()
