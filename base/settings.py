"""The settings tables of a scenario file, ``[diagnoser]`` and ``[deploy]``, validated into their dataclasses.

``fdi.base.loader`` reads the file and hands each table here; every key and its
default is documented in ``docs/scenario.md``.
"""

from __future__ import annotations

from typing import Literal, cast

from fdi.base.scenario import CLOCKS, DECISIONS, DETECTORS, RESTART_POLICIES, DeploySettings, DiagnoserSettings
from fdi.base.tables import Table
from fdi.protocol.messages import Clock

__all__ = ["deploy_settings", "diagnoser_settings"]


def diagnoser_settings(dt: Table) -> DiagnoserSettings:
    d = DiagnoserSettings()
    out = DiagnoserSettings(
        detector=dt.string("detector", d.detector, choices=DETECTORS),
        decision=dt.string("decision", d.decision, choices=DECISIONS),
        warmup=dt.number("warmup", d.warmup),
        decision_window=dt.number("decision_window", d.decision_window, strict=True),
        decision_window_max=dt.number("decision_window_max", d.decision_window_max, strict=True),
        clear_after=dt.number("clear_after", d.clear_after, strict=True),
        persistence=dt.integer("persistence", d.persistence, minimum=1),
        cusum_nu=dt.number("cusum_nu", d.cusum_nu, strict=True),
        cusum_h=dt.number("cusum_h", d.cusum_h, strict=True),
        isum_window=dt.integer("isum_window", d.isum_window, minimum=2),
        isum_nu=dt.number("isum_nu", d.isum_nu, strict=True),
        isum_h=dt.number("isum_h", d.isum_h, strict=True),
        glr_window=dt.integer("glr_window", d.glr_window, minimum=2),
        glr_h=dt.number("glr_h", d.glr_h, strict=True),
        dropout=dt.integer("dropout", d.dropout, minimum=1),
        nis_window=dt.integer("nis_window", d.nis_window, minimum=1),
        nis_alpha=dt.number("nis_alpha", d.nis_alpha, strict=True, maximum=0.5),
        calibration_runs=dt.integer("calibration_runs", d.calibration_runs, minimum=1),
        calibration_seed=dt.integer("calibration_seed", d.calibration_seed),
        sigma=dt.number("sigma", d.sigma, strict=True),
        silence=dt.number("silence", d.silence, strict=True),
        lost_after=dt.number("lost_after", d.lost_after, strict=True),
        late_lag=dt.number("late_lag", d.late_lag, strict=True),
        late_stale=dt.integer("late_stale", d.late_stale),
        late_stale_mean=dt.number("late_stale_mean", d.late_stale_mean),
        late_window=dt.number("late_window", d.late_window, strict=True),
        late_settle=dt.number("late_settle", d.late_settle),
        late_settle_max=dt.number("late_settle_max", d.late_settle_max, strict=True),
        overload_share=dt.number("overload_share", d.overload_share, strict=True, maximum=1.0),
        overload_min=dt.integer("overload_min", d.overload_min, minimum=1),
    )
    if out.lost_after < out.silence:
        raise dt.fail("lost_after", f"a time no shorter than silence ({out.silence:g} s)", out.lost_after)
    if out.decision_window_max < out.decision_window:
        raise dt.fail(
            "decision_window_max",
            f"a time no shorter than decision_window ({out.decision_window:g} s)",
            out.decision_window_max,
        )
    if out.late_settle_max < out.late_settle:
        raise dt.fail(
            "late_settle_max", f"a time no shorter than late_settle ({out.late_settle:g} s)", out.late_settle_max
        )
    dt.finish()
    return out


def _robots_per_process(dt: Table, default: int | str) -> int | Literal["auto"]:
    """``robots_per_process``: a whole number >= 1, or ``"auto"`` (fdi up picks K for the machine it runs on)."""
    if dt.data.get("robots_per_process") == "auto":
        dt.raw("robots_per_process")
        return "auto"
    if isinstance(dt.data.get("robots_per_process"), str):
        raise dt.fail("robots_per_process", 'a whole number >= 1, or "auto"', dt.raw("robots_per_process"))
    return dt.integer("robots_per_process", default if isinstance(default, int) else 1, minimum=1)


def deploy_settings(dt: Table) -> DeploySettings:
    d = DeploySettings()
    out = DeploySettings(
        clock=cast(Clock, dt.string("clock", d.clock, choices=CLOCKS)),
        speed=dt.number("speed", d.speed, strict=True),
        restart=dt.string("restart", d.restart, choices=RESTART_POLICIES),
        max_restarts=dt.integer("max_restarts", d.max_restarts),
        ready_timeout=dt.number("ready_timeout", d.ready_timeout, strict=True),
        batch=dt.integer("batch", d.batch, minimum=1),
        robots_per_process=_robots_per_process(dt, d.robots_per_process),
        diagnosers=dt.integer("diagnosers", d.diagnosers, minimum=1),
        routers=dt.integer("routers", d.routers, minimum=1, maximum=2),
        diagnoser_shards=dt.integer("diagnoser_shards", d.diagnoser_shards, minimum=1),
    )
    dt.finish()
    return out
