"""Identification (``fdi.diagnoser.identify``): an isolated robot's fault named by kind, target, onset and size.

The bank's decision rules on synthetic residuals (a shape it knows, one it does not, a dropout, extra noise),
the bank through a thresholds file, and the paper's faults through the simulator and the diagnoser core, as
``fdi sim``, ``fdi up`` and ``fdi mc`` feed it. ``tests/test_deploy.py`` and ``tests/test_host_deploy.py`` check
the same through ``fdi up`` at one process per robot and in hosts; ``tests/test_ros2.py`` on ``/diagnostics``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.path import Sinusoid
from fdi.base.scenario import Scenario
from fdi.diagnoser.identify import DIRECTIONS, FIXED, Identifier, Signatures, answer_event, window_steps
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.summary import identified
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ThresholdsError
from fdi.protocol.codec import decode, encode
from fdi.ros2.health import FleetHealth

TE = 0.01
W = window_steps(TE)


def _bank() -> Signatures:
    """A made-up bank: one phase, each fixed direction a distinct shape on distinct channels, unit spreads."""
    n = np.arange(W, dtype=float)
    response = np.zeros((1, W, 6, len(FIXED)))
    response[0, :, 0, 0] = np.exp(-n / 5.0)  # offset x: a decaying innovation spike
    response[0, :, 2, 0] = 1.0
    response[0, :, 1, 1] = np.exp(-n / 5.0)  # offset y
    response[0, :, 3, 1] = 1.0
    response[0, :, 2, 2] = n * TE  # drift x: a ramp in the reference
    response[0, :, 3, 3] = n * TE
    response[0, :, 5, 5] = n * TE  # actuator_bias a: a ramp in speed
    response[0, :, 4, 4] = n * TE  # actuator_bias omega: a ramp in heading
    return Signatures(np.zeros(1), math.inf, response, np.zeros(6), np.full(6, 0.02), np.ones(len(DIRECTIONS)))


def _identifier(bank: Signatures) -> Identifier:
    still = Sinusoid(speed=0.0, amplitude=0.0, frequency=1.0)  # a robot at rest: the driven shapes are 0
    return Identifier(("m",), {"m": bank}, still, {"m": (0.0, 0.0)}, TE)


def _fed(
    added: np.ndarray, onset: int, steps: int, measured: bool = True, commands: np.ndarray | None = None
) -> Identifier:
    """An identifier fed ``steps`` of white noise (the bank's spread) plus ``added`` (W, 6) from ``onset``, and each
    step's command (``commands`` (steps, 2); unknown without)."""
    bank = _bank()
    ident = _identifier(bank)
    rng = np.random.default_rng(7)  # the same noise for every test, whatever ran before
    for k in range(steps):
        y = rng.normal(0.0, bank.scale)
        if onset <= k < onset + len(added):
            y = y + added[k - onset]
        innov = y[:2] if measured or k < onset else (math.nan, math.nan)
        ident.push(0, k, innov, y[2:], (math.nan, math.nan) if commands is None else commands[k])
    return ident


def test_a_known_shape_is_named_with_its_onset_and_an_interval_that_holds_its_size() -> None:
    bank = _bank()
    added = 0.3 * bank.response[0, :, :, 0]  # a 0.3 m offset in x at step 600
    answer = _fed(added, 600, 800).identify("m", k_alarm=610, k_now=799)
    assert (answer.kind, answer.target) == ("offset", "x")
    assert abs(answer.onset - 6.0) <= 2 * TE
    assert answer.size is not None and answer.size[1] <= 0.3 <= answer.size[2]
    ramp = 0.5 * bank.response[0, :, :, 5]  # a 0.5 m/s^2 acceleration bias
    answer = _fed(ramp, 600, 850).identify("m", k_alarm=700, k_now=849)
    assert (answer.kind, answer.target) == ("actuator_bias", "a") and answer.size is not None
    assert abs(answer.size[0] - 0.5) < 0.02 and abs(answer.onset - 6.0) <= 0.1  # a ramp's onset is vaguer


def test_a_growing_response_is_fitted_from_its_onset_not_from_its_alarm() -> None:
    """Every onset is fitted on the same data: a window of its own from the alarm would reach further into the
    ramp, explain more of it and win, with a size too big for the onset it names (as it did)."""
    n = np.arange(W + 200, dtype=float)
    ramp = np.zeros((len(n), 6))
    ramp[:, 5] = 0.5 * n * TE  # a 0.5 m/s^2 acceleration bias, for longer than a window
    answer = _fed(ramp, 600, 600 + len(n)).identify("m", k_alarm=700, k_now=600 + len(n) - 1)
    assert (answer.kind, answer.target) == ("actuator_bias", "a") and answer.size is not None
    assert abs(answer.onset - 6.0) <= 0.1 and abs(answer.size[0] - 0.5) < 0.02, answer


def test_a_lost_actuator_is_fitted_on_the_command_the_robot_made_not_the_paths() -> None:
    """A loss of ``m`` takes ``m u`` off the command ``u`` the robot made, feedback and all. The robot here rests (the
    path's command is 0), and only the command each residual carries shows a loss; without it the same residuals
    are no loss at all (a turn-rate loss of 0.5 on the paper's master came out a bias of -0.74 that way)."""
    steps, onset, loss = 900, 600, 0.4
    commands = np.zeros((steps, 2))
    commands[:, 0] = 2.0 * np.sin(2 * np.pi * 0.5 * np.arange(steps) * TE)  # a turn rate that changes sign
    pulse = _bank().impulse()[0, :, 4, 4]  # the turn-rate bias's response to a unit pulse, in the heading
    lost = -loss * commands[onset - 1 : onset - 1 + W, 0]  # what the filter's prediction missed, each step
    added = np.zeros((W, 6))
    added[:, 4] = np.convolve(pulse, lost)[:W]
    known = _fed(added, onset, steps, commands=commands).identify("m", k_alarm=620, k_now=steps - 1)
    assert (known.kind, known.target) == ("actuator_loss", "omega") and known.size is not None, known
    assert abs(known.size[0] - loss) < 0.05 and abs(known.onset - onset * TE) <= 0.1
    unknown = _fed(added, onset, steps).identify("m", k_alarm=620, k_now=steps - 1)
    assert unknown.kind != "actuator_loss", unknown


def test_a_shape_the_bank_does_not_know_is_unidentified_not_a_confident_wrong_name() -> None:
    n = np.arange(W)
    wobble = np.zeros((W, 6))
    wobble[:, 2] = 0.2 * np.sin(2 * np.pi * 3.0 * n * TE)  # 3 Hz in the reference's x: no fault of the bank's
    wobble[:, 3] = 0.2 * np.cos(2 * np.pi * 3.0 * n * TE)
    answer = _fed(wobble, 600, 800).identify("m", k_alarm=610, k_now=799)
    assert answer.kind is None and answer.size is None
    event = answer_event("m", answer, 8.0, "isum_x")
    assert (event.kind, event.robot, event.channel) == ("unidentified", "m", "isum_x")


def test_a_dropout_and_extra_noise_are_named_by_what_they_do_to_the_measurement() -> None:
    answer = _fed(np.zeros((W, 6)), 600, 800, measured=False).identify("m", k_alarm=601, k_now=799)
    assert answer.kind == "dropout" and answer.size is None and abs(answer.onset - 6.0) <= 0.1
    bank = _bank()
    gain = bank.noise_gain()[0]  # the offset's pulse: what one unit of extra noise variance adds
    extra = np.zeros((W, 6))
    extra[:, 0] = np.random.default_rng(8).normal(
        0.0, 0.1 * math.sqrt(gain), W
    )  # 0.1 m of extra noise on x, through the filter
    answer = _fed(extra, 600, 800).identify("m", k_alarm=602, k_now=799)
    assert (answer.kind, answer.target) == ("noise", "x") and answer.size is not None
    assert answer.size[1] <= 0.1 <= answer.size[2] and answer.size[2] - answer.size[1] < 0.1


def test_a_bank_goes_through_a_thresholds_file_and_a_broken_one_is_refused_by_name(
    paper_thresholds: Thresholds,
) -> None:
    bank = paper_thresholds.signatures["s1"]
    back = Signatures.from_dict(bank.as_dict(), "signatures.s1")
    np.testing.assert_allclose(back.response, bank.response, rtol=1e-6, atol=1e-7)  # float32 on disk
    assert back.period == bank.period and back.phases.tolist() == bank.phases.tolist()
    broken = bank.as_dict() | {"kappa": [1.0, 2.0]}
    with pytest.raises(ThresholdsError, match=r"signatures\.s1\.kappa: expected shape \(10,\), got \(2,\)"):
        Signatures.from_dict(broken, "signatures.s1")
    with pytest.raises(ThresholdsError, match=r"signatures\.s1\.response: expected its shape and base64"):
        Signatures.from_dict(bank.as_dict() | {"response": {"shape": [1], "float32": "not base64!"}}, "signatures.s1")


def test_an_identified_event_travels_and_reaches_a_robots_status() -> None:
    answer = _fed(0.3 * _bank().response[0, :, :, 0], 600, 800).identify("m", k_alarm=610, k_now=799)
    event = answer_event("m", answer, 6.6, "nis")
    assert event.kind == "identified" and event.channel == "offset:x" and len(event.size) == 3
    assert decode(encode(event, 1, 0.0)).msg == event
    assert "identified m channel offset:x onset 6.00 s size 0.299 [" in event.text()
    health = FleetHealth(("m",))
    health.on_event(event)
    (status,) = health.statuses()
    values = {v["key"]: v["value"] for v in status["values"]}
    assert values["fault kind"] == "offset" and values["fault target"] == "x"
    assert values["fault magnitude"].startswith("0.299")
    (row,) = identified([event])
    assert (row["robot"], row["kind"], row["target"]) == ("m", "offset", "x") and row["low"] <= 0.3 <= row["high"]


def _final(scenario: Scenario, thresholds: Thresholds, fault: Fault) -> tuple[dict, list]:
    run = replace(scenario, faults=(fault,), duration=22.0)
    _, out = diagnose(run, simulate(run).residuals_in_order(), thresholds)
    return out, [e for e in out["events"] if e["kind"] in ("identified", "unidentified")]


@pytest.mark.slow  # five runs of 22 s: in make test, not in make test-fast
@pytest.mark.parametrize(
    ("fault", "kind", "size"),
    [
        (Fault("s1", "offset", "x", 0.5, 15.0), "offset:x", 0.5),
        (Fault("m", "offset", "y", 0.2, 15.0), "offset:y", 0.2),
        (Fault("s2", "stuck", "x", 0.0, 15.0), "stuck:x", None),
        (Fault("s1", "noise", "x", 0.2, 15.0, 20.0), "noise:x", 0.2),
        (Fault("m", "actuator_bias", "a", 0.3, 15.0), "actuator_bias:a", 0.3),
        (Fault("m", "actuator_loss", "omega", 0.5, 15.0), "actuator_loss:omega", 0.5),  # a bias, when path-driven
    ],
    ids=["offset-s1", "offset-y-m", "stuck-s2", "noise-s1", "bias-m", "turn-loss-m"],
)
def test_the_papers_faults_are_named_by_the_diagnoser_core(
    paper: Scenario, paper_thresholds: Thresholds, fault: Fault, kind: str, size: float | None
) -> None:
    out, said = _final(paper, paper_thresholds, fault)
    assert out["isolated"] == [fault.robot], out["events"]
    (last,) = out["identified"]
    assert last["robot"] == fault.robot and f"{last['kind']}:{last['target']}" == kind, said
    iso = next(e["t"] for e in out["events"] if e["kind"] == "isolated")
    first = next(e for e in said if e["kind"] == "identified" and e["channel"] == kind)
    assert first["t"] - iso <= 2.0  # named within 2 s of the isolation
    # A loss shows only as the command it takes grows: its onset is found within 2 s (the first alarm is late)
    assert abs(last["onset"] - fault.start) <= (2.0 if fault.kind == "actuator_loss" else 1.0)
    if size is None:
        assert last["magnitude"] is None
    else:
        assert abs(last["magnitude"] - size) <= 0.5 * size, last


def test_a_fault_free_run_and_a_fleet_without_a_bank_identify_nothing(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    clean = replace(paper, faults=(), duration=40.0, seed=3)
    _, out = diagnose(clean, simulate(clean).residuals_in_order(), paper_thresholds)
    assert out["identified"] == [] and out["isolated"] == []
    run = replace(paper, duration=20.0)
    _, out = diagnose(run, simulate(run).residuals_in_order(), replace(paper_thresholds, signatures={}))
    assert out["isolated"] == ["m"] and out["identified"] == []  # isolated still, named by nobody


def test_the_campaign_counts_right_answers_crossed_classes_and_magnitude_errors() -> None:
    from fdi.experiments.campaign import _identification_table

    def run(kind: str, got: str, magnitude: float | None = None, after: float | None = None) -> dict:
        return {"kind": kind, "identified": got, "magnitude": magnitude, "identified_after_s": after}

    runs = [
        run("offset", "offset:x", 0.55, 0.5),  # right, 10 % over
        run("offset", "actuator_bias:a", 0.2),  # a sensor fault taken for an actuator's
        run("actuator_bias", "actuator_bias:a", 0.24, 1.5),  # right, 20 % under
        run("stuck", "unidentified"),  # said so: not crossed
        run("crash", "none"),  # told by its silence: not counted
    ]
    table = _identification_table(("offset", "actuator_bias", "stuck", "crash"), runs)
    assert table["identification"]["offset:x"] == {"offset:x": 1, "actuator_bias:a": 1}
    assert table["identification"]["none"] == {"none": 1}
    assert table["identified_right"] == 0.5 and table["sensor_actuator_confused"] == 0.25
    assert table["magnitude_error_median"] == pytest.approx(0.15)
    assert table["identified_after_s_median"] == pytest.approx(1.0)


def test_fdi_mc_identifies_the_robots_its_verdicts_isolate_each_run_as_alone(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    """The batch's runs are stepped again for the identifier; a run's answer does not depend on the runs beside it."""
    from fdi.experiments.batch_identify import identify_runs
    from fdi.experiments.mc import run_shard

    run = replace(paper, duration=22.0)
    seeds = (10_000, 10_001, 10_002)
    (result,) = run_shard(run, paper_thresholds, [run.diagnoser], seeds)
    assert result.isolated == 3 and result.identified == {"offset:x": {"offset:x": 3}}
    assert len(result.magnitude_errors) == 3 and max(result.magnitude_errors) < 0.1
    out = result.identification_figures()
    assert out["identified_right"] == 1.0 and out["false_identifications"] == 0
    k_alarm = round(15.0 / run.te)
    together = identify_runs(run, paper_thresholds, seeds, {(0, "m", k_alarm), (2, "m", k_alarm)})
    alone = identify_runs(run, paper_thresholds, seeds[2:], {(0, "m", k_alarm)})
    assert together[(2, "m", k_alarm)] == alone[(0, "m", k_alarm)] != together[(0, "m", k_alarm)]
    assert identify_runs(run, replace(paper_thresholds, signatures={}), seeds, {(0, "m", k_alarm)}) == {}


def test_fdi_mc_counts_a_fault_free_robots_identification_as_false_and_unidentified_as_not() -> None:
    from fdi.diagnoser.identify import Answer
    from fdi.experiments.batch_identify import count
    from fdi.experiments.mc import BatchResult

    result = BatchResult(2, 3, 30.0, 2.0, 1, 0, False, {}, 1, 0.0, 0.0)
    count(result, (), {"s1": Answer("offset", "x", 12.0, (0.2, 0.1, 0.3))})
    count(result, (), {"s2": Answer(None, "", 12.0, None)})
    fault = Fault(robot="m", kind="actuator_bias", target="a", magnitude=0.3, start=15.0)
    count(result, (fault,), {})  # the faulty robot was not isolated
    out = result.identification_figures()
    assert out["identification"] == {"none": {"offset:x": 1, "unidentified": 1}, "actuator_bias:a": {"none": 1}}
    assert out["false_identifications"] == 1 and out["identified_right"] == 0.0
