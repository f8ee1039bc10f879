"""The filterpy-based EKF against an independent plain-numpy EKF on the same data."""

from __future__ import annotations

import math

import numpy as np

from fdi.agents.ekf import UnicycleEkf
from fdi.base.scenario import EkfTuning
from fdi.plants import unicycle


def plain_ekf(x0: np.ndarray, zs: np.ndarray, us: np.ndarray, tuning: EkfTuning, te: float):
    """Textbook EKF written out with numpy only (the test oracle)."""
    x = x0.copy()
    P = np.eye(4) * tuning.p0
    Q = np.eye(4) * tuning.q
    R = np.eye(2) * tuning.r
    H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    out = []
    for k, z in enumerate(zs):
        if k > 0:
            th, v = x[2], x[3]
            w, a = us[k - 1]
            F = np.array(
                [
                    [1, 0, -te * v * math.sin(th), te * math.cos(th)],
                    [0, 1, te * v * math.cos(th), te * math.sin(th)],
                    [0, 0, 1, 0],
                    [0, 0, 0, 1],
                ]
            )
            x = np.array([x[0] + te * v * math.cos(th), x[1] + te * v * math.sin(th), th + te * w, v + te * a])
            P = F @ P @ F.T + Q
        nu = z - H @ x
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ nu
        IKH = np.eye(4) - K @ H
        P = IKH @ P @ IKH.T + K @ R @ K.T
        out.append((x.copy(), P.copy(), nu.copy(), float(nu @ np.linalg.solve(S, nu))))
    return out


def test_matches_plain_numpy_ekf() -> None:
    rng = np.random.default_rng(3)
    te = 0.01
    tuning = EkfTuning()
    x_true = np.array([0.0, 0.0, 0.3, 0.8])
    zs, us = [], []
    for _ in range(500):
        u = np.array([0.5 * math.sin(len(us) * 0.01), 0.1])
        zs.append(unicycle.h(x_true) + rng.normal(0, 0.02, 2))
        us.append(u)
        x_true = unicycle.f(0.0, x_true, u, te)
    zs_a, us_a = np.array(zs), np.array(us)
    x0 = np.array([0.05, -0.05, 0.25, 0.7])
    ref = plain_ekf(x0, zs_a, us_a, tuning, te)
    ekf = UnicycleEkf(x0, tuning, te)
    for k in range(len(zs)):
        step = ekf.step(zs_a[k], us_a[k - 1] if k else np.zeros(2))
        x, P, nu, nis = ref[k]
        np.testing.assert_allclose(step.x_post, x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(step.P_post, P, rtol=1e-9, atol=1e-14)
        assert step.innovation is not None
        np.testing.assert_allclose(step.innovation, nu, rtol=1e-9, atol=1e-12)
        assert math.isclose(step.nis, nis, rel_tol=1e-9)


def test_no_measurement_is_prediction_only() -> None:
    ekf = UnicycleEkf(np.array([0.0, 0.0, 0.0, 1.0]), EkfTuning(), 0.01)
    ekf.step(np.array([0.0, 0.0]), np.zeros(2))
    step = ekf.step(None, np.zeros(2))
    assert step.innovation is None and math.isnan(step.nis)
    np.testing.assert_allclose(step.x_post, [0.01, 0.0, 0.0, 1.0])
    assert np.trace(step.P_post) > np.trace(step.P_prior) - 1e-12


def test_estimates_unmeasured_heading_and_speed() -> None:
    rng = np.random.default_rng(5)
    te = 0.01
    x_true = np.array([0.0, 0.0, 0.7, 1.2])
    ekf = UnicycleEkf(np.array([0.0, 0.0, 0.0, 0.5]), EkfTuning(), te)
    u = np.zeros(2)
    for _ in range(1500):
        step = ekf.step(unicycle.h(x_true) + rng.normal(0, 0.02, 2), u)
        x_true = unicycle.f(0.0, x_true, u, te)
    assert abs(step.x_post[2] - 0.7) < 0.05
    assert abs(step.x_post[3] - 1.2) < 0.05


def test_closed_form_update_equals_filterpys_general_update() -> None:
    rng = np.random.default_rng(5)
    ekf = UnicycleEkf(np.array([0.0, 0.0, 0.3, 0.5]), EkfTuning(q=1e-3, r=0.02**2, p0=0.1), 0.01)
    general = UnicycleEkf(np.array([0.0, 0.0, 0.3, 0.5]), EkfTuning(q=1e-3, r=0.02**2, p0=0.1), 0.01)
    for _ in range(50):
        u = rng.normal(0.0, 0.5, 2)
        for f in (ekf, general):
            f.F = unicycle.jacobian_f(f.x[:, 0], f.te)
            f.predict(u=u)
        z = ekf.x[:2, 0] + rng.normal(0.0, 0.05, 2)
        ekf.update_position(z)
        # filterpy's own, general update, with scipy's inverse
        general.update(z.reshape(2, 1), HJacobian=unicycle.jacobian_h, Hx=lambda x: unicycle.h(x[:, 0]).reshape(2, 1))
        for name in ("x", "P", "S", "SI", "K", "y"):
            np.testing.assert_allclose(getattr(ekf, name), getattr(general, name), rtol=1e-10, atol=1e-14)


def test_the_robot_process_imports_filterpys_ekf_without_scipy() -> None:
    import subprocess
    import sys

    code = (
        "import sys, fdi.agents.process as p, fdi.agents.ekf as e\n"
        "print('scipy' in sys.modules, e.UnicycleEkf.__mro__[1].__module__, e.UnicycleEkf.__mro__[1].__name__)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "filterpy.kalman.EKF", "ExtendedKalmanFilter"]
