"""The soak: 10 minutes of the paper fleet in real time (marker ``soak``: ``make soak``, not in ``make test``)."""

from __future__ import annotations

import sys

import pytest

from .helpers import ROOT

pytestmark = [pytest.mark.soak, pytest.mark.multiprocess, pytest.mark.timeout(1200)]

#: KB per minute a process may still grow after its first minute: 10 minutes of it are under 2 MB.
GROWTH_BOUND_KB_PER_MIN = 200.0


def test_ten_minutes_in_real_time_stay_flat_lossless_and_quiet() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from soak import soak

    out = soak(10.0)
    for name, p in out["processes"].items():
        assert p["growth_kb_per_min"] < GROWTH_BOUND_KB_PER_MIN, (name, p)
    assert out["complete"] and out["false_alarms"] == 0, out
    assert out["emulated_lost"] == 0
    for robot, n in out["diagnoser_received"].items():
        assert n == out["residuals_expected_per_robot"], (robot, n)
