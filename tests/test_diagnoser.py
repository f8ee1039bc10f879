"""Detectors and the decision logic on synthetic residual streams."""

from __future__ import annotations

import json
import math
import random
from dataclasses import replace

import pytest

from fdi.diagnoser.channels import CALIBRATED, window_sums
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.detectors import RobotDetector
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Band, Thresholds, load
from fdi.errors import ThresholdsError
from fdi.protocol.messages import Residual

from .helpers import CHAIN, IDS, crashed_s1, fleet_stream, res, settings, unit_thresholds


def isum_thresholds(window: int, ids: tuple[str, ...] = IDS) -> Thresholds:
    """Unit bands on every channel, the window sums' included (as if calibrated over ``window`` samples)."""
    bands = {r: {c: Band(0.0, 1.0 if c != "nis" else 2.0) for c in CALIBRATED} for r in ids}
    return Thresholds("synthetic", ids, bands, warmup=0.0, runs=1, isum_window=window)


def alarms(det: RobotDetector, msgs: list[Residual]) -> list[set[str]]:
    return [{s.channel for s in det.update(m) if s.alarm} for m in msgs]


def test_paper_rule_fires_on_a_single_sample_beyond_3_sigma() -> None:
    det = RobotDetector("m", unit_thresholds(), settings(detector="paper"))
    out = alarms(det, [res("m", 0, 2.9), res("m", 1, 3.1), res("m", 2, 0.0)])
    assert out == [set(), {"ref_x"}, set()]


def test_persistence_needs_k_consecutive_samples() -> None:
    det = RobotDetector("m", unit_thresholds(), settings(detector="persistence", persistence=3))
    out = alarms(det, [res("m", k, v) for k, v in enumerate([4, 4, 0, 4, 4, 4])])
    assert ["ref_x" in a for a in out] == [False, False, False, False, False, True]


def test_cusum_accumulates_only_the_excess_beyond_nu() -> None:
    det = RobotDetector("m", unit_thresholds(), settings(detector="cusum", cusum_nu=3.0, cusum_h=10.0))
    # 3.5 sigma forever: excess 0.5 per sample -> alarm at the 20th sample.
    out = alarms(det, [res("m", k, 3.5) for k in range(25)])
    first = next(i for i, a in enumerate(out) if "ref_x" in a)
    assert first == 19
    # A large fault trips it at once.
    det2 = RobotDetector("m", unit_thresholds(), settings(detector="cusum", cusum_nu=3.0, cusum_h=10.0))
    assert "ref_x" in alarms(det2, [res("m", 0, 25.0)])[0]


def test_a_non_finite_reference_residual_holds_what_was_accumulated() -> None:
    # Offline files or a faulty robot can carry NaN: it must not reset CUSUM (a fault would move downstream).
    det = RobotDetector("m", unit_thresholds(), settings(detector="cusum", cusum_nu=3.0, cusum_h=10.0))
    stream = [res("m", k, 3.5) for k in range(10)] + [res("m", 10, math.nan), res("m", 11, math.inf)]
    stream += [res("m", k, 3.5) for k in range(12, 22)]
    out = alarms(det, stream)
    assert next(i for i, a in enumerate(out) if "ref_x" in a) == 21  # 20 samples of excess 0.5, NaNs skipped
    per = RobotDetector("m", unit_thresholds(), settings(detector="persistence", persistence=3))
    seen = alarms(per, [res("m", 0, 4), res("m", 1, 4), res("m", 2, math.nan), res("m", 3, 4)])
    assert ["ref_x" in a for a in seen] == [False, False, False, True]


def test_cusum_alarm_holds_until_the_excess_drains() -> None:
    det = RobotDetector("m", unit_thresholds(), settings(detector="cusum", cusum_nu=3.0, cusum_h=10.0))
    out = alarms(det, [res("m", 0, 20.0)] + [res("m", k, 0.0) for k in range(1, 10)])
    # g = 17 after the spike, drains by 3 per quiet sample -> quiet after 6 more samples.
    assert ["ref_x" in a for a in out] == [True] * 6 + [False] * 4


def test_nis_chi_square_window() -> None:
    det = RobotDetector("m", unit_thresholds(), settings(detector="cusum", nis_window=5, nis_alpha=1e-3))
    quiet = alarms(det, [res("m", k, nis=2.0) for k in range(20)])
    assert not any("nis" in a for a in quiet)
    loud = alarms(det, [res("m", 20, nis=200.0)])
    assert "nis" in loud[0]


def test_dropout_fires_the_innovation_channel() -> None:
    for kind, channel in (("cusum", "nis"), ("paper", "dropout")):
        det = RobotDetector("m", unit_thresholds(), settings(detector=kind, dropout=4))
        out = alarms(det, [res("m", k, measured=False) for k in range(5)])
        assert [channel in a for a in out] == [False, False, False, True, True]


def test_window_sums_count_a_missing_value_as_zero() -> None:
    out = window_sums([1.0, 2.0, math.nan, 4.0, 5.0], 3)
    assert math.isnan(out[0]) and math.isnan(out[1]) and out[2:] == [3.0, 6.0, 9.0]


def test_isum_crosses_on_the_side_of_the_step_and_holds_until_both_sides_drain() -> None:
    s = settings(detector="isum", isum_window=4, isum_nu=3.0, isum_h=10.0)
    det = RobotDetector("m", isum_thresholds(4), s)
    # A +1 step on innov_x: the 4-sample sum climbs to 4 (z = 4 with a unit band), 1 of excess per sample.
    states = [next(c for c in det.update(res("m", k, innov=1.0 if k >= 10 else 0.0)) if c.channel == "isum_x")
              for k in range(40)]  # fmt: skip
    first = next(k for k, c in enumerate(states) if c.alarm)
    # Sums 1, 2, 3 add nothing above nu = 3, then 1 per sample: 10 reached at the 10th sample with sum 4.
    assert first == 10 + 3 + 9 and states[first].direction == 1
    assert not any(c.alarm for c in states[:first])
    # The same step negated crosses on the other side.
    neg = RobotDetector("m", isum_thresholds(4), s)
    down = [next(c for c in neg.update(res("m", k, innov=-1.0)) if c.channel == "isum_x") for k in range(30)]
    assert {c.direction for c in down if c.alarm} == {-1}
    # A window calibrated over another length is refused by name.
    with pytest.raises(ThresholdsError, match="isum_window is 4: calibrate again"):
        RobotDetector("m", isum_thresholds(8), s)


def local_diagnose(
    msgs: list[Residual], adjacency: tuple[tuple[int, ...], ...] = CHAIN, vectorised: bool | None = None, **kw: object
) -> Diagnoser:
    s = settings(detector="isum", decision="local", isum_window=4, isum_nu=3.0, isum_h=10.0, **kw)
    d = Diagnoser(SignatureTable.from_adjacency(IDS, adjacency), isum_thresholds(4), s, vectorised=vectorised)
    for m in msgs:
        d.push(m)
    d.finish()
    return d


def stream(n: int, ref: dict[str, tuple[int, int, float]], innov: dict[str, tuple[int, int, float]]) -> list[Residual]:
    """The chain for ``n`` steps; ``ref[robot] = (from, to, value)`` and ``innov`` the same, NIS quiet."""

    def at(table: dict[str, tuple[int, int, float]], r: str, k: int) -> float:
        start, end, value = table.get(r, (n, n, 0.0))
        return value if start <= k < end else 0.0

    return [res(r, k, at(ref, r, k), innov=at(innov, r, k)) for k in range(n) for r in IDS]


def verdicts(d: Diagnoser) -> list[tuple[str, str | None]]:
    return [(e.kind, e.robot) for e in d.ordered_events() if e.kind not in ("alarm",)]


def test_local_an_innovation_alarm_isolates_its_robot_at_once() -> None:
    d = local_diagnose(stream(300, ref={"m": (50, 300, 6.0)}, innov={"m": (50, 300, 2.0)}))
    iso = next(e for e in d.events if e.kind == "isolated")
    assert (iso.robot, iso.channel) == ("m", "isum_x")
    assert iso.t < 0.5 + 0.2  # at the alarm, not at the end of the 0.5 s decision window
    assert [k for k, _ in verdicts(d)] == ["detected", "isolated"]


def test_local_two_faults_at_once_are_both_isolated() -> None:
    d = local_diagnose(stream(300, ref={}, innov={"m": (50, 300, 2.0), "s2": (80, 300, -2.0)}))
    assert [(k, r) for k, r in verdicts(d) if k == "isolated"] == [("isolated", "m"), ("isolated", "s2")]


def test_local_a_pattern_that_shows_downstream_first_waits_for_its_source() -> None:
    # s2's reference fires first, s1's only 1.2 s later (an actuator fault of s1): no innovation at all.
    faulty = stream(800, ref={"s2": (100, 800, 6.0), "s1": (220, 800, 6.0)}, innov={})
    local = local_diagnose(faulty, decision_window_max=2.0)
    assert [e.robot for e in local.events if e.kind == "isolated"] == ["s1"]
    opened = next(e for e in local.events if e.kind == "detected")
    assert opened.robot == "s2"
    assert next(e for e in local.events if e.kind == "isolated").t == pytest.approx(opened.t + 2.0, abs=0.011)
    # Without the wait (the table rule, or a window that cannot grow) s2 takes the blame.
    table = diagnose(faulty, decision="table", detector="cusum")
    assert [e.robot for e in table.events if e.kind == "isolated"] == ["s2"]
    short = local_diagnose(faulty, decision_window_max=0.5)
    assert [e.robot for e in short.events if e.kind == "isolated"] == ["s2"]


def test_local_reference_alarms_no_single_robot_explains_name_the_upstream_ones() -> None:
    star = ((0, 0, 0), (1, 0, 0), (1, 0, 0))  # m -> s1, m -> s2
    d = local_diagnose(stream(800, ref={"s1": (100, 800, 6.0), "s2": (100, 800, 6.0)}, innov={}), star,
                       decision_window_max=1.0)  # fmt: skip
    amb = next(e for e in d.events if e.kind in ("isolated", "ambiguous"))
    assert amb.kind == "ambiguous" and amb.candidates == ("m",)  # m explains both; or s1 and s2 together


def test_local_a_step_that_persists_is_never_cleared_and_one_that_ends_is() -> None:
    # The step's own response: +2 for a while, then a reverse lobe (-2) within the window; the fault then holds.
    lobe = {"s2": (50, 70, 2.0)}
    reverse = [res("s2", k, innov=-2.0) for k in range(70, 80)]
    held = stream(600, ref={}, innov=lobe)
    held = [m for m in held if not (m.robot == "s2" and 70 <= m.k < 80)] + reverse
    held.sort(key=lambda m: (m.k, IDS.index(m.robot)))
    assert [k for k, _ in verdicts(local_diagnose(held))] == ["detected", "isolated"]
    # The bias ends at step 300: a new alarm on the other side releases the step, and the episode clears.
    ended = [m if not (m.robot == "s2" and 300 <= m.k < 320) else replace(m, innov=(-2.0, 0.0)) for m in held]
    assert [k for k, _ in verdicts(local_diagnose(ended))] == ["detected", "isolated", "cleared"]
    cleared = next(e for e in local_diagnose(ended).events if e.kind == "cleared")
    assert cleared.robot == "s2" and cleared.t > 3.2
    # The fleet path, beside the episode (the others over arrays, s2 one by one), clears it at the same step.
    fleet = local_diagnose(ended, vectorised=True)
    assert fleet.events == local_diagnose(ended).events
    assert fleet.fleet is not None and fleet.fleet.partial_steps > 0


def diagnose(msgs: list[Residual], **kw: object) -> Diagnoser:
    d = Diagnoser(SignatureTable.from_adjacency(IDS, CHAIN), unit_thresholds(), settings(**{"detector": "paper", **kw}))
    for m in msgs:
        d.push(m)
    d.finish()
    return d


def test_master_fault_pattern_is_isolated() -> None:
    stream = fleet_stream(200, {"m": (50, 5.0, 50.0), "s1": (60, 5.0, 1.0), "s2": (70, 5.0, 1.0)})
    d = diagnose(stream)
    kinds = [(e.kind, e.robot) for e in d.events if e.kind != "alarm"]
    assert kinds[:2] == [("detected", "m"), ("isolated", "m")]
    iso = next(e for e in d.events if e.kind == "isolated")
    assert iso.signature == (1, 1, 1, 1, 0, 0)
    assert iso.t == pytest.approx(0.5 + 0.5)


def test_arrival_order_does_not_change_the_events() -> None:
    stream = fleet_stream(300, {"s1": (100, 6.0, 40.0), "s2": (120, 6.0, 1.0)})
    reference = [(e.kind, e.t, e.robot, e.signature) for e in diagnose(stream).events]
    shuffled = stream[:]
    random.Random(4).shuffle(shuffled)
    # Delivery reorders across robots but keeps each robot's own order (one Zenoh publisher per key).
    per_robot = {r: [m for m in stream if m.robot == r] for r in IDS}
    interleaved = [per_robot[m.robot].pop(0) for m in shuffled]
    assert [(e.kind, e.t, e.robot, e.signature) for e in diagnose(interleaved).events] == reference
    assert ("isolated", "s1") in [(e.kind, e.robot) for e in diagnose(interleaved).events]


def test_ambiguous_pattern_reports_candidates() -> None:
    # Only the master's reference residual fires: no exact signature.
    d = diagnose(fleet_stream(200, {"m": (50, 5.0, 1.0)}))
    amb = next(e for e in d.events if e.kind in ("isolated", "ambiguous"))
    assert amb.kind == "ambiguous" and "m" in amb.candidates


def test_cleared_after_quiet_period() -> None:
    stream = []
    for k in range(300):
        for r in IDS:
            stream.append(
                res(
                    r,
                    k,
                    5.0 if (r == "s2" and 50 <= k < 80) else 0.0,
                    50.0 if (r == "s2" and 50 <= k < 80) else 1.0,
                    innov=0,
                )
            )
    events = [e.kind for e in diagnose(stream).events if e.kind != "alarm"]
    assert events == ["detected", "isolated", "cleared"]


def test_a_lost_robot_is_isolated_and_its_stale_follower_is_not_blamed() -> None:
    d = diagnose(crashed_s1(), silence=0.2, lost_after=0.6)
    kinds = [(e.kind, e.robot, e.t) for e in d.ordered_events() if e.kind != "alarm"]
    # s2 is late (stale inputs) long before its drift; s1 is silent, then lost: s1 is blamed.
    assert [(k, r) for k, r, _ in kinds[:5]] == [
        ("late", "s2"),
        ("silent", "s1"),
        ("lost", "s1"),
        ("detected", "s1"),
        ("isolated", "s1"),
    ]
    assert kinds[1][2] == pytest.approx(0.99 + 0.2) and kinds[2][2] == pytest.approx(0.99 + 0.6)
    assert not any(a.robot == "s2" for a in d.alarm_onsets)


def test_a_robot_silent_for_less_than_lost_after_is_never_blamed() -> None:
    # s1 is stopped from step 100 to 205 (SIGSTOP), then runs the steps it owes back to back:
    # its backlog arrives in one burst, in its own order, once the others have reached step 205.
    stream = fleet_stream(400, {})
    burst = [m for m in stream if m.robot == "s1" and 100 <= m.k <= 205]
    others = [m for m in stream if m not in burst]
    others = [replace(m, stale=m.k - 99) if m.robot == "s2" and 100 <= m.k <= 205 else m for m in others]
    cut = next(i for i, m in enumerate(others) if m.k == 206)
    d = diagnose(others[:cut] + burst + others[cut:], silence=0.2, lost_after=1.5, late_settle=0.1)
    kinds = [(e.kind, e.robot) for e in d.ordered_events()]
    assert kinds == [("late", "s2"), ("silent", "s1"), ("resumed", "s1"), ("resumed", "s2")]
    # The backlog came after the evaluation had passed it: dropped and counted, never judged.
    assert d.dropped()["s1"] == len(burst)


def test_thresholds_round_trip_and_fleet_check(tmp_path) -> None:  # type: ignore[no-untyped-def]
    th = unit_thresholds()
    p = tmp_path / "t.json"
    th.save(p)
    back = load(p, IDS)
    assert back.band("s1", "ref_v") == th.band("s1", "ref_v")
    with pytest.raises(
        ThresholdsError, match=r"robots: thresholds are for \['m', 's1', 's2'\], the scenario has \['a'\]"
    ):
        load(p, ("a",))
    p.write_text("{}")
    with pytest.raises(ThresholdsError, match="format: expected 'fdi-thresholds/2'"):
        load(p)
    p.write_text('{"format": "fdi-thresholds/1"}')
    with pytest.raises(ThresholdsError, match="an older file: calibrate again"):
        load(p)
    # A band of zero width would divide by zero in every detector: refused with its place named.
    th.save(p)
    data = json.loads(p.read_text())
    for bad, shown in ((0.0, "0.0"), (float("nan"), "nan"), (-1.0, "-1.0")):
        data["channels"]["s1"]["innov_x"]["std"] = bad
        p.write_text(json.dumps(data))
        expected = rf"channels\.s1\.innov_x: expected a finite mean and a finite std > 0, got .*{shown}"
        with pytest.raises(ThresholdsError, match=expected):
            load(p)


@pytest.mark.parametrize(("p", "dof"), [(0.95, 2), (1 - 1e-6, 20), (0.5, 10), (0.999, 4)])
def test_chi2_quantile_matches_scipy(p: float, dof: int) -> None:
    from scipy.stats import chi2 as scipy_chi2

    from fdi.diagnoser import chi2

    assert chi2.quantile(p, dof) == pytest.approx(float(scipy_chi2.ppf(p, dof)), rel=1e-9)


def test_a_robot_hovering_at_the_silence_limit_is_declared_once() -> None:
    # m's residuals lag 0.25-0.35 s behind the others, around the 0.3 s limit.
    stream = []
    for k in range(600):
        for r in ("s1", "s2"):
            stream.append(res(r, k))
        lag = 25 + (k // 7) % 11
        if k >= lag:
            stream.append(res("m", k - lag))
    d = diagnose(stream, silence=0.3)
    assert [e.robot for e in d.events if e.kind == "silent"] == ["m"]


def test_diagnoser_feed_applies_loss_deterministically() -> None:
    from fdi.base.loader import load
    from fdi.diagnoser.pipeline import diagnoser_feed
    from fdi.protocol.links import LinkSpec

    from .helpers import PAPER

    s = load(PAPER).with_link(LinkSpec("s1", "diagnoser", loss=0.25))
    msgs = [res(r, k) for k in range(2000) for r in IDS]
    a, b = diagnoser_feed(s, msgs), diagnoser_feed(s, msgs)
    assert a == b
    kept = sum(m.robot == "s1" for m in a)
    assert 1350 < kept < 1650 and sum(m.robot == "m" for m in a) == 2000


def test_a_restarted_diagnoser_keeps_the_verdict_it_takes_over() -> None:
    """A fault still on after a restart is neither detected nor isolated a second time."""
    stream = fleet_stream(400, {"m": (50, 5.0, 50.0), "s1": (60, 5.0, 1.0), "s2": (70, 5.0, 1.0)})
    first = diagnose([m for m in stream if m.k < 200])
    before = list(first.events)
    assert [(e.kind, e.robot) for e in before if e.kind != "alarm"] == [("detected", "m"), ("isolated", "m")]
    # Only s1 and s2 still fire after the restart (m's filter has absorbed its bias): alone they read as s1.
    after = [m for m in fleet_stream(400, {"s1": (0, 5.0, 1.0), "s2": (0, 5.0, 1.0)}) if m.k >= 250]

    table = SignatureTable.from_adjacency(IDS, CHAIN)

    def restarted(remember: bool) -> list[tuple[str, str | None]]:
        d = Diagnoser(table, unit_thresholds(), settings(detector="paper"), own_silence=False)  # as a live shell
        if remember:
            d.remember(before)
        for m in after:
            d.push(m)
        d.finish()
        return [(e.kind, e.robot) for e in d.events if e.kind != "alarm"]

    assert ("isolated", "s1") in restarted(remember=False)  # what a diagnoser with no past concludes
    assert restarted(remember=True) == [("detected", "m"), ("isolated", "m")]


def test_a_restarted_diagnoser_decides_the_window_it_took_over_open() -> None:
    stream = fleet_stream(400, {"m": (50, 5.0, 50.0), "s1": (60, 5.0, 1.0), "s2": (70, 5.0, 1.0)})
    first = diagnose([m for m in stream if m.k < 80])  # detected at 0.5 s, window open until 1.0 s
    assert [e.kind for e in first.events if e.kind != "alarm"][:1] == ["detected"]
    table = SignatureTable.from_adjacency(IDS, CHAIN)
    d = Diagnoser(table, unit_thresholds(), settings(detector="paper"), own_silence=False)
    d.remember([e for e in first.events if e.kind != "isolated" and e.t < 0.8])
    for m in fleet_stream(400, {})[3 * 90 :]:
        d.push(m)
    d.finish()
    iso = [e for e in d.events if e.kind == "isolated"]
    assert [(e.robot, e.signature) for e in iso] == [("m", (1, 1, 1, 1, 0, 0))]
