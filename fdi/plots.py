"""Figures of a run, equivalent to the paper's: trajectories, x/y against time,
control inputs, and residuals with their threshold bands and the fault onset.

Figures are made with matplotlib's object API (``Figure``, no pyplot), so writing
them never changes the backend of a caller's session (a notebook keeps its own);
:func:`draw_residual` draws on an ``Axes`` the caller passes in.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from fdi.base.fault import Fault
from fdi.base.path import Sinusoid
from fdi.base.trace import Trace
from fdi.diagnoser.thresholds import Thresholds

if TYPE_CHECKING:
    from fdi.results import RobotRun

__all__ = ["check_channel", "draw_residual", "plot_all", "plot_run"]

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")


def _desired(path: Sinusoid, t: np.ndarray) -> np.ndarray:
    return np.array([path.at(float(s)).p for s in t]).reshape(-1, 2)


def _mark_faults(ax: Axes, faults: tuple[Fault, ...], robot: str | None = None) -> None:
    for f in faults:
        if robot is None or f.robot == robot:
            ax.axvline(f.start, color="k", ls="--", lw=0.8)


def plot_all(
    trace: Trace,
    path: Sinusoid,
    faults: tuple[Fault, ...],
    outdir: str | Path,
    thresholds: Thresholds | None = None,
    sigma: float = 3.0,
    title: str = "",
) -> list[Path]:
    """Write every figure as a PNG under ``outdir``; return the files."""
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    ids = list(trace.robots)
    files: list[Path] = []
    suffix = f" ({title})" if title else ""
    any_t = next((rt.t() for rt in trace.robots.values() if rt.truth), np.zeros(1))
    pd = _desired(path, any_t)

    fig = Figure(figsize=(9, 4.5))
    ax = fig.subplots()
    ax.plot(pd[:, 0], pd[:, 1], "k--", lw=1.2, label="desired")
    for i, r in enumerate(ids):
        x = trace.robots[r].x()
        if len(x):
            ax.plot(x[:, 0], x[:, 1], color=COLOURS[i % len(COLOURS)], lw=1, label=r)
    for f in faults:
        rt = trace.robots.get(f.robot)
        if rt is not None and rt.truth:
            t = rt.t()
            k = int(np.searchsorted(t, f.start))
            if k < len(t):
                p = rt.x()[k]
                ax.plot(p[0], p[1], "kx", ms=8)
                ax.annotate(f"{f.kind} on {f.robot}", (p[0], p[1]), textcoords="offset points", xytext=(5, 8))
    ax.set(xlabel="x (m)", ylabel="y (m)", title="Trajectories: desired, master and slaves" + suffix)
    ax.legend()
    ax.grid(alpha=0.3)
    files.append(_save(fig, out / "trajectories.png"))

    fig = Figure(figsize=(9, 6))
    axes = fig.subplots(2, 1, sharex=True)
    for c, (ax, name) in enumerate(zip(axes, ("x", "y"), strict=True)):
        ax.plot(any_t, pd[:, c], "k--", lw=1.2, label="desired")
        for i, r in enumerate(ids):
            rt = trace.robots[r]
            if rt.truth:
                ax.plot(rt.t(), rt.x()[:, c], color=COLOURS[i % len(COLOURS)], lw=1, label=r)
        _mark_faults(ax, faults)
        ax.set(ylabel=f"{name} (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=len(ids) + 1, fontsize=8)
    axes[0].set_title("Position against time" + suffix)
    axes[1].set_xlabel("t (s)")
    files.append(_save(fig, out / "positions.png"))

    fig = Figure(figsize=(9, 2.4 * len(ids)))
    axes = fig.subplots(len(ids), 1, sharex=True, squeeze=False)
    for i, r in enumerate(ids):
        ax = axes[i, 0]
        rt = trace.robots[r]
        if rt.state:
            u = rt.u()
            ax.plot(rt.u_t(), u[:, 0], lw=1, label="omega (rad/s)")
            ax.plot(rt.u_t(), u[:, 1], lw=1, label="a (m/s²)")
        _mark_faults(ax, faults)
        ax.set(ylabel=r)
        ax.set_ylim(*_robust_limits(rt.u() if rt.state else np.zeros((1, 2))))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0, 0].set_title("Control inputs" + suffix)
    axes[-1, 0].set_xlabel("t (s)")
    files.append(_save(fig, out / "controls.png"))

    labels = ("r_x (m)", "r_y (m)", "r_theta (rad)", "r_v (m/s)")
    chans = ("ref_x", "ref_y", "ref_theta", "ref_v")
    fig = Figure(figsize=(4.2 * len(ids), 10))
    axes = fig.subplots(5, len(ids), sharex=True, squeeze=False)
    for i, r in enumerate(ids):
        rt = trace.robots[r]
        if not rt.residual:
            continue
        t, ref, nis = rt.r_t(), rt.ref(), rt.nis()
        for c in range(4):
            ax = axes[c, i]
            ax.plot(t, ref[:, c], color=COLOURS[i % len(COLOURS)], lw=0.8)
            if thresholds is not None and r in thresholds.bands:
                b = thresholds.band(r, chans[c])
                ax.axhspan(b.mean - sigma * b.std, b.mean + sigma * b.std, color="0.85", zorder=0)
            _mark_faults(ax, faults)
            ax.set_ylabel(labels[c])
            ax.set_ylim(*_robust_limits(ref[:, c : c + 1]))
            ax.grid(alpha=0.3)
        ax = axes[4, i]
        ax.semilogy(t, np.maximum(nis, 1e-3), color=COLOURS[i % len(COLOURS)], lw=0.6)
        _mark_faults(ax, faults)
        ax.set_ylabel("NIS")
        ax.set_xlabel("t (s)")
        ax.grid(alpha=0.3)
        axes[0, i].set_title(f"residuals of {r}")
    fig.suptitle("Residuals, 3-sigma bands (grey) and fault onset (dashed)" + suffix)
    files.append(_save(fig, out / "residuals.png"))
    return files


def _robust_limits(a: np.ndarray) -> tuple[float, float]:
    """Axis limits that ignore the start-up transient's spike."""
    finite = a[np.isfinite(a)]
    if finite.size == 0:
        return (-1.0, 1.0)
    lo, hi = np.percentile(finite, [0.2, 99.8])
    pad = 0.15 * (hi - lo) + 1e-3
    return (float(lo - pad), float(hi + pad))


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


#: Each residual channel's column in :class:`~fdi.results.RobotRun` and its axis label.
_CHANNELS = {
    "ref_x": ("reference", 0, "r_x (m)"),
    "ref_y": ("reference", 1, "r_y (m)"),
    "ref_theta": ("reference", 2, "r_theta (rad)"),
    "ref_v": ("reference", 3, "r_v (m/s)"),
    "innov_x": ("innovation", 0, "nu_x (m)"),
    "innov_y": ("innovation", 1, "nu_y (m)"),
}


def check_channel(channel: str) -> None:
    """Raise :class:`ValueError`, naming the channels, unless ``channel`` is one :func:`draw_residual` draws."""
    if channel not in _CHANNELS:
        raise ValueError(f"channel: expected one of {', '.join(_CHANNELS)}, got {channel!r}")


def draw_residual(
    ax: Axes, run: RobotRun, channel: str, band: tuple[float, float] | None, faults: tuple[Fault, ...] = ()
) -> Axes:
    """One robot's residual ``channel`` against time on ``ax``, its band shaded, the faults' onsets dashed."""
    check_channel(channel)
    family, column, label = _CHANNELS[channel]
    values = getattr(run, family)[:, column]
    (line,) = ax.plot(run.t, values, lw=0.8, label=run.robot)
    if band is not None:
        ax.axhspan(band[0], band[1], color=line.get_color(), alpha=0.12, zorder=0)
    _mark_faults(ax, tuple(f for f in faults if len(run.t) and f.start <= run.t[-1]), run.robot)
    ax.set(xlabel="t (s)", ylabel=label)
    ax.legend(fontsize=8)
    return ax


def plot_run(run_dir: Path) -> list[Path]:
    """The figures of a deployed run, drawn from its recording (and its thresholds, if saved)."""
    from fdi.diagnoser import thresholds as th
    from fdi.recorder.reader import read_recording

    rec = read_recording(run_dir / "recording.mcap")
    path = run_dir / "thresholds.json"
    bands = th.load(path, rec.scenario.ids) if path.exists() else None
    return plot_all(
        rec.trace,
        rec.scenario.path,
        rec.faults,
        run_dir / "plots",
        bands,
        rec.scenario.diagnoser.sigma,
        f"{rec.scenario.name}, distributed",
    )
