"""Bounded statistics: percentiles close to the exact ones, in memory that does not grow."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.protocol.stats import FleetTicks, LatencyStats, LogHistogram, TickStats


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(min_value=1e-5, max_value=10.0), min_size=1, max_size=400), st.sampled_from([0, 1, 50, 99, 100])
)
def test_percentiles_are_within_half_a_bin_of_a_sample_near_the_exact_rank(values: list[float], q: int) -> None:
    h = LogHistogram()
    for v in values:
        h.add(v)
    got = h.percentile(q)
    ordered = sorted(values)
    rank = q / 100 * (len(values) - 1)
    # The histogram answers with a sample of rank floor(rank) or ceil(rank), read to within a bin (2.3 %).
    low, high = ordered[int(np.floor(rank))], ordered[int(np.ceil(rank))]
    assert low / 1.024 <= got <= high * 1.024


def test_memory_is_fixed_and_extremes_are_exact() -> None:
    h = LogHistogram()
    size = h.counts.nbytes
    rng = np.random.default_rng(0)
    for v in rng.lognormal(-7, 1, 100_000):
        h.add(float(v))
    assert h.counts.nbytes == size and h.n == 100_000
    assert h.percentile(100) == h.max and h.percentile(0) == h.min
    exact = np.percentile(rng.lognormal(-7, 1, 100_000), 50)
    assert abs(h.percentile(50) / exact - 1) < 0.03


def test_zero_and_out_of_range_values_are_counted_not_lost() -> None:
    h = LogHistogram()
    for v in (0.0, 0.0, 5e4):
        h.add(v)
    assert h.n == 3 and h.percentile(0) == 0.0 and h.percentile(100) == 5e4


def test_latency_summary_reads_milliseconds() -> None:
    s = LatencyStats()
    for i in range(1, 101):
        s.add(i * 1e-3, 0.1)
    out = s.summary()
    assert out["n"] == 100
    assert abs(out["transport_p50_ms"] - 50.5) < 1.5 and abs(out["transport_p99_ms"] - 99) < 2.5
    assert abs(out["emulated_mean_ms"] - 100.0) < 1e-9
    assert abs(out["p50"] - 150.5) < 4
    assert LatencyStats().summary() == {"n": 0}


def test_tick_stats_count_late_and_stale_ticks() -> None:
    t = TickStats(period=0.01)
    for lag, stale in [(0.0, 0), (0.005, 1), (0.02, 0), (0.5, 3)]:
        t.add(lag, stale)
    out = t.summary()
    assert out["ticks"] == 4 and out["late_ticks"] == 2
    assert out["stale_ticks"] == 2 and out["stale_max"] == 3
    assert out["lag_ms_max"] == 500.0


def test_values_added_at_once_count_as_added_one_by_one() -> None:
    """A batch's steps arrive together: ``add(v, n)`` is ``n`` times ``add(v)``, percentiles and sums included."""
    at_once, one_by_one = LatencyStats(), LatencyStats()
    for transport, emulated, n in ((0.002, 0.0, 10), (0.0005, 0.01, 3), (0.04, 0.0, 1)):
        at_once.add(transport, emulated, n)
        for _ in range(n):
            one_by_one.add(transport, emulated)
    assert at_once.summary() == one_by_one.summary()
    assert at_once.summary()["n"] == 14


@given(st.lists(st.tuples(st.floats(0.0, 0.05), st.lists(st.integers(0, 3), min_size=5, max_size=5)), max_size=40))
@settings(max_examples=40, deadline=None, derandomize=True)
def test_a_hosts_ticks_are_each_robots_own(ticks: list[tuple[float, list[int]]]) -> None:
    """Robots that tick together, some of them at a time (a crashed one stops): each as its own TickStats."""
    fleet = FleetTicks(0.01, 5)
    own = [TickStats(0.01) for _ in range(5)]
    for j, (lag, stale) in enumerate(ticks):
        rows = np.array([i for i in range(5) if (i + j) % 4], dtype=int)  # a different subset each tick
        fleet.add(rows, lag, np.array(stale))
        for i in rows.tolist():
            own[i].add(lag, stale[i])
    for i in range(5):
        assert fleet.of(i).summary() == own[i].summary(), i
