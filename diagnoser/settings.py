"""Tunable settings of the diagnoser, read from a scenario's ``[diagnoser]`` table."""

from __future__ import annotations

from dataclasses import dataclass

#: Selectable detectors; see ``diagnoser.detectors`` for what each one does.
DETECTORS = ("paper", "persistence", "cusum")


@dataclass(frozen=True, slots=True)
class DiagnoserSettings:
    """Detector, decision and calibration parameters.

    Parameters
    ----------
    detector : ``paper`` (the paper's per-sample 3-sigma rule), ``persistence``
        (k consecutive samples beyond 3 sigma) or ``cusum`` (the default: CUSUM of
        the excess beyond ``cusum_nu`` sigma on reference residuals, chi-square test of the
        windowed NIS on innovations).
    warmup : seconds skipped at the start, by calibration and by detection.
    decision_window : seconds alarms are latched after the first one before the
        pattern is matched against the signature table.
    clear_after : seconds every residual must stay quiet before ``cleared``.
    persistence : consecutive samples beyond threshold that raise an alarm.
    cusum_nu, cusum_h : reference value (in sigmas) and alarm level (in sigma-samples
        of accumulated excess) of the CUSUM on reference residuals.
    dropout : consecutive steps without a measurement that fire the innovation.
    nis_window, nis_alpha : window length (samples) and false-alarm probability
        of the chi-square test on the summed NIS.
    calibration_runs, calibration_seed : fault-free runs (seeds
        ``calibration_seed + i``) the thresholds are computed from.
    sigma : threshold multiplier (3 as in the paper).
    silence : seconds a robot's residuals may lag the fleet's before it is declared
        ``silent`` (a timing condition: it leaves the evaluation order, nothing is
        blamed). Wall-clock seconds in a realtime run, simulation seconds offline.
    lost_after : seconds after its last residual that a silent robot is declared
        ``lost``; a lost robot is a fault of that robot and goes to the decision.
        Wall-clock seconds in a realtime run, simulation seconds offline.
    late_lag : wall-clock seconds a robot's step may start after its tick before
        the robot is ``late`` (``lag``). A late step with fresh inputs computes what
        the simulator computes, so this only marks a fleet that no longer keeps real time.
    late_stale : steps a sample's inputs may be staler than calibration saw before
        the robot is ``late`` (``stale``).
    late_stale_mean : the same for the mean staleness over ``late_window`` seconds
        (a sustained extra age moves the reference residual; isolated spikes do not).
    late_window : seconds of that mean.
    late_settle : after a late condition ends, seconds every robot it affected
        must keep its reference residuals under ``cusum_nu`` sigma before they are
        judged again (the condition then ends with ``resumed``).
    late_settle_max : they are judged again at the latest this long after it ended.
    """

    detector: str = "cusum"
    warmup: float = 5.0
    decision_window: float = 2.0
    clear_after: float = 2.0
    persistence: int = 5
    cusum_nu: float = 4.0
    cusum_h: float = 40.0
    dropout: int = 10
    nis_window: int = 10
    nis_alpha: float = 1e-6
    calibration_runs: int = 5
    calibration_seed: int = 1000
    sigma: float = 3.0
    silence: float = 0.5
    lost_after: float = 2.0
    late_lag: float = 1.0
    late_stale: int = 10
    late_stale_mean: float = 1.5
    late_window: float = 1.0
    late_settle: float = 0.5
    late_settle_max: float = 10.0
