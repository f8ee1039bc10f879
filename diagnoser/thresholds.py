"""Thresholds: per robot and channel, the mean and sigma of fault-free residuals.

Calibration (paper sec. 3.1) runs the scenario without faults, drops the first
``warmup`` seconds and takes the mean and standard deviation of each channel; the
detectors use ``mean +- sigma * std`` (3 sigma by default). Calibration also keeps
how stale the robots' inputs were (:class:`Staleness`): the diagnoser declares a
robot ``late`` only beyond that, plus a measured margin. Thresholds are a JSON file
tied to the fleet and the scenario they were computed from.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fdi.diagnoser.channels import CHANNELS, INNOVATION, ISUM, values, window_sums
from fdi.diagnoser.glr import GlrModel
from fdi.diagnoser.identify import Signatures
from fdi.errors import ThresholdsError
from fdi.protocol.messages import Residual

FORMAT = "fdi-thresholds/2"


@dataclass(frozen=True, slots=True)
class Band:
    """Fault-free statistics of one channel."""

    mean: float
    std: float


@dataclass(frozen=True, slots=True)
class Staleness:
    """The input staleness (``Residual.stale``, steps) one robot had in the calibration runs.

    ``max`` is the largest single sample, ``mean_max`` the largest mean over a
    window of ``late_window`` seconds. Both are 0 on unimpaired links; loss and
    jitter make a robot hold older messages, and the thresholds were learnt so.
    """

    max: int = 0
    mean_max: float = 0.0


@dataclass(frozen=True, slots=True)
class Thresholds:
    """Calibrated bands for every robot and channel, and the staleness they were learnt under."""

    scenario: str
    robots: tuple[str, ...]
    bands: Mapping[str, Mapping[str, Band]]
    warmup: float
    runs: int
    seeds: tuple[int, ...] = ()
    staleness: Mapping[str, Staleness] = field(default_factory=dict)
    #: Samples the ``isum_*`` bands were summed over (0: the file has none).
    isum_window: int = 0
    #: Per robot, the ``glr`` test's whitening filter and response (``fdi.diagnoser.glr``); empty: none calibrated.
    glr: Mapping[str, GlrModel] = field(default_factory=dict)
    #: Per robot, identification's bank of fault signatures (``fdi.diagnoser.identify``); empty: none calibrated.
    signatures: Mapping[str, Signatures] = field(default_factory=dict)

    def band(self, robot: str, channel: str) -> Band:
        return self.bands[robot][channel]

    def check_isum(self, window: int) -> None:
        """Raise ThresholdsError unless the ``isum_*`` bands were calibrated over ``window`` samples."""
        if self.isum_window != window:
            got = f"over {self.isum_window} samples" if self.isum_window else "without isum bands"
            raise ThresholdsError(
                f"thresholds of {self.scenario!r} were calibrated {got}, the scenario's [diagnoser] "
                f"isum_window is {window}: calibrate again (fdi calibrate) or set isum_window = {self.isum_window}"
            )

    def glr_model(self, robot: str, window: int) -> GlrModel:
        """``robot``'s ``glr`` model; ThresholdsError unless it was calibrated over ``window`` samples."""
        model = self.glr.get(robot)
        if model is None or model.window != window:
            got = f"over {model.window} samples" if model is not None else "without glr models"
            raise ThresholdsError(
                f"thresholds of {self.scenario!r} were calibrated {got}, the scenario's [diagnoser] glr_window is "
                f'{window}: calibrate again with detector = "glr" (fdi calibrate SCENARIO --detector glr)'
            )
        return model

    def stale(self, robot: str) -> Staleness:
        """The calibrated staleness of ``robot`` (none if the file did not record it)."""
        return self.staleness.get(robot, Staleness())

    def to_json(self) -> dict[str, Any]:
        return (
            {
                "format": FORMAT,
                "scenario": self.scenario,
                "robots": list(self.robots),
                "warmup": self.warmup,
                "runs": self.runs,
                "seeds": list(self.seeds),
                "channels": {
                    r: {c: {"mean": b.mean, "std": b.std} for c, b in chans.items()} for r, chans in self.bands.items()
                },
                "staleness": {r: {"max": self.stale(r).max, "mean_max": self.stale(r).mean_max} for r in self.robots},
                "isum_window": self.isum_window,
            }
            | ({"glr": {r: m.as_dict() for r, m in self.glr.items()}} if self.glr else {})
            | ({"signatures": {r: b.as_dict() for r, b in self.signatures.items()}} if self.signatures else {})
        )

    def to_text(self) -> str:
        """The thresholds file's text (what :meth:`save` writes)."""
        return json.dumps(self.to_json(), indent=2) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_text())


def channel_samples(
    residuals: Iterable[Residual], robots: tuple[str, ...], warmup: float, isum_window: int
) -> dict[str, NDArray[np.float64]]:
    """Per robot, an ``(n, len(CHANNELS) + 2)`` array of channel values after ``warmup``.

    The last two columns are the innovation components summed over the last
    ``isum_window`` samples after the warm-up (NaN until the window is full), as
    the ``isum`` detector sums them.
    """
    rows: dict[str, list[list[float]]] = {r: [] for r in robots}
    for msg in residuals:
        if msg.t >= warmup and msg.robot in rows:
            v = values(msg)
            rows[msg.robot].append([v[c] for c in CHANNELS])
    out = {}
    for r, x in rows.items():
        a = np.asarray(x, dtype=float).reshape(-1, len(CHANNELS))
        sums = [window_sums(a[:, CHANNELS.index(c)].tolist(), isum_window) for c in INNOVATION]
        out[r] = (
            np.column_stack([a, *[np.asarray(s_, dtype=float) for s_ in sums]])
            if len(a)
            else np.empty((0, len(CHANNELS) + len(ISUM)))
        )
    return out


def staleness(
    residuals: Iterable[Residual], robots: tuple[str, ...], warmup: float, window: float
) -> dict[str, Staleness]:
    """Per robot, the largest staleness and the largest mean over ``window`` seconds after ``warmup``.

    ``residuals`` must come in step order per robot (as a trace gives them).
    """
    recent: dict[str, deque[tuple[float, int]]] = {r: deque() for r in robots}
    total = dict.fromkeys(robots, 0)
    top = dict.fromkeys(robots, 0)
    top_mean = dict.fromkeys(robots, 0.0)
    for msg in residuals:
        r = msg.robot
        if msg.t < warmup or r not in recent:
            continue
        q = recent[r]
        q.append((msg.t, msg.stale))
        total[r] += msg.stale
        while q[0][0] <= msg.t - window:
            total[r] -= q.popleft()[1]
        top[r] = max(top[r], msg.stale)
        top_mean[r] = max(top_mean[r], total[r] / len(q))
    return {r: Staleness(top[r], round(top_mean[r], 6)) for r in robots}


#: What calibration takes from one fault-free run: channel samples and staleness, per robot.
RunSamples = tuple[Mapping[str, NDArray[np.float64]], Mapping[str, Staleness]]


def calibrate(
    runs: Iterable[RunSamples],
    robots: tuple[str, ...],
    warmup: float,
    scenario: str,
    seeds: tuple[int, ...] = (),
    isum_window: int = 0,
) -> Thresholds:
    """Mean and std of every channel over fault-free runs (:func:`channel_samples`, :func:`staleness`).

    ``isum_window`` is the window the samples' sums were taken over.
    """
    per_robot: dict[str, list[NDArray[np.float64]]] = {r: [] for r in robots}
    stale = {r: Staleness() for r in robots}
    n_runs = 0
    for samples, run_stale in runs:
        n_runs += 1
        for r in robots:
            per_robot[r].append(samples[r])
            got = run_stale.get(r, Staleness())
            stale[r] = Staleness(max(stale[r].max, got.max), max(stale[r].mean_max, got.mean_max))
    bands: dict[str, dict[str, Band]] = {}
    for r in robots:
        columns = (*CHANNELS, *ISUM)
        data = np.concatenate(per_robot[r]) if per_robot[r] else np.empty((0, len(columns)))
        bands[r] = {}
        for j, c in enumerate(columns):
            xs = data[:, j]
            xs = xs[np.isfinite(xs)]
            if xs.size < 2:
                raise ThresholdsError(f"calibration: robot {r!r} channel {c!r} has no fault-free samples after warmup")
            bands[r][c] = Band(float(xs.mean()), max(float(xs.std()), 1e-12))
    return Thresholds(scenario, robots, bands, warmup, n_runs, seeds, stale, isum_window)


def load(path: str | Path, robots: tuple[str, ...] | None = None) -> Thresholds:
    """Read a thresholds file; with ``robots``, check it covers exactly that fleet."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except OSError as e:
        raise ThresholdsError(f"{p}: cannot read thresholds: {e.strerror}") from e
    except json.JSONDecodeError as e:
        raise ThresholdsError(f"{p}: not JSON: {e}") from e
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else data
        hint = " (an older file: calibrate again with `fdi calibrate`)" if got == "fdi-thresholds/1" else ""
        raise ThresholdsError(f"{p}: format: expected {FORMAT!r}, got {got!r}{hint}")
    try:
        fleet = tuple(str(r) for r in data["robots"])
    except (KeyError, TypeError) as e:
        raise ThresholdsError(f"{p}: robots: expected a list of robot ids") from e
    if robots is not None and tuple(robots) != fleet:
        raise ThresholdsError(f"{p}: robots: thresholds are for {list(fleet)}, the scenario has {list(robots)}")
    try:
        isum_window = int(data.get("isum_window", 0))
    except (TypeError, ValueError) as e:
        raise ThresholdsError(f"{p}: isum_window: expected a whole number of samples ({e!r})") from e
    bands: dict[str, dict[str, Band]] = {}
    for r in fleet:
        bands[r] = {}
        for c in (*CHANNELS, *ISUM) if isum_window else CHANNELS:
            try:
                entry = data["channels"][r][c]
                band = Band(float(entry["mean"]), float(entry["std"]))
            except (KeyError, TypeError, ValueError) as e:
                raise ThresholdsError(f"{p}: channels.{r}.{c}: expected {{mean, std}} numbers ({e!r})") from e
            if not (math.isfinite(band.mean) and math.isfinite(band.std) and band.std > 0.0):
                raise ThresholdsError(
                    f"{p}: channels.{r}.{c}: expected a finite mean and a finite std > 0, "
                    f"got {band.mean!r}, {band.std!r}"
                )
            bands[r][c] = band
    stale: dict[str, Staleness] = {}
    for r in fleet:
        try:
            entry = data["staleness"][r]
            stale[r] = Staleness(int(entry["max"]), float(entry["mean_max"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ThresholdsError(f"{p}: staleness.{r}: expected {{max, mean_max}} numbers ({e!r})") from e
    glr_data = data.get("glr", {})
    if not isinstance(glr_data, dict) or not set(glr_data) <= set(fleet):
        raise ThresholdsError(f"{p}: glr: expected a model per robot of {list(fleet)}")
    glr = {r: GlrModel.from_dict(entry, f"{p}: glr.{r}") for r, entry in glr_data.items()}
    banks = data.get("signatures", {})
    if not isinstance(banks, dict) or not set(banks) <= set(fleet):
        raise ThresholdsError(f"{p}: signatures: expected a bank per robot of {list(fleet)}")
    signatures = {r: Signatures.from_dict(entry, f"{p}: signatures.{r}") for r, entry in banks.items()}
    try:
        th = Thresholds(
            scenario=str(data["scenario"]),
            robots=fleet,
            bands=bands,
            warmup=float(data["warmup"]),
            runs=int(data["runs"]),
            seeds=tuple(int(s) for s in data.get("seeds", [])),
            staleness=stale,
            isum_window=isum_window,
            glr=glr,
            signatures=signatures,
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ThresholdsError(f"{p}: missing or malformed entry {e}") from e
    return th
