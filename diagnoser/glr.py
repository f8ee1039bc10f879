"""The ``glr`` detector's test: a generalised likelihood ratio over the onset, on the whitened innovations.

A sensor offset ``b`` on a robot's x (or y) measurement changes its innovations by
``b r_n``, ``n`` steps after the onset, where ``r`` is the filter's response to a
unit offset (measured at calibration from paired runs, :func:`response`). The
fault-free innovations are not white (the filter's Q makes them anti-correlated),
so they are whitened first by a vector autoregression fitted to fault-free runs
(``w_t = e_t - sum_i A_i e_{t-i}``, ``w ~ N(0, W)``), and the response with them
(``h_n``, the same filter applied to ``r``). For an onset ``n`` steps ago and each
direction ``a`` (an offset in x or in y), the log-likelihood ratio maximised over
the offset's size is

    g(n, a) = S(n, a)^2 / (2 F(n, a)),   S(n, a) = sum_{j<=n} h_j(a)' W^-1 w_{t-n+j},
                                         F(n, a) = sum_{j<=n} h_j(a)' W^-1 h_j(a),

the matched filter's output squared over its energy, and the statistic is its
largest value over the last ``window`` onsets and both directions. Its sign is the
offset's. Each new innovation adds ``h_n' W^-1 w_t`` to the sum of every onset
``n`` steps back: ``window`` x 2 products a step, kept in a ring so that nothing is
shifted (:class:`GlrState`).

The sizes: ``K = b^2 F / 2`` is the divergence the bound (``fdi.experiments.bound``)
measures on the same innovations, so the test finds a fault once ``K`` is past its
threshold ``glr_h`` by the noise's spread, whatever the fault's size; and for a
sensor offset nearly all of ``K`` comes within a second, after which the filter has
absorbed the offset (``docs/detection.md``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fdi.diagnoser.autoregression import fit_var
from fdi.errors import ThresholdsError

__all__ = ["GlrModel", "GlrState", "checked_arrays", "fit", "response"]

Array = NDArray[np.float64]
#: Lags of the whitening autoregression (0.2 s at te = 0.01 s), as the bound's.
ORDER = 20
#: The size (m) of the offsets the response is measured with: small enough for the response to be linear.
PROBE = 0.1


@dataclass(frozen=True, eq=False)
class GlrModel:
    """One robot's whitening filter and unit responses, from calibration."""

    mean: Array  # (2,): the innovations' fault-free mean
    coef: Array  # (order, 2, 2): A_1 .. A_order
    w_inv: Array  # (2, 2): W^-1
    response: Array  # (window, 2 channels, 2 directions): the innovations' change per metre of offset in x, in y

    @property
    def order(self) -> int:
        return int(self.coef.shape[0])

    @property
    def window(self) -> int:
        return int(self.response.shape[0])

    def whitened_response(self) -> Array:
        """``h``: the response through the whitening filter, (window, 2, 2)."""
        r = self.response
        h = r.copy()
        for i in range(1, min(self.order, len(r) - 1) + 1):
            h[i:] -= np.einsum("cd,nda->nca", self.coef[i - 1], r[:-i])
        return h

    def energy(self) -> Array:
        """``F(n, a)``, cumulative over the onset's age ``n``: (window, 2)."""
        h = self.whitened_response()
        per: Array = np.einsum("nca,cd,nda->na", h, self.w_inv, h)
        return np.cumsum(per, axis=0)

    def as_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "coef": self.coef.tolist(), "w_inv": self.w_inv.tolist(),
                "response": self.response.tolist()}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> GlrModel:
        """A model from a thresholds file's entry; ThresholdsError naming ``where`` if it is malformed."""
        shapes = {"mean": (2,), "coef": (None, 2, 2), "w_inv": (2, 2), "response": (None, 2, 2)}
        arrays = checked_arrays(data, shapes, where)
        if len(arrays["response"]) < 1 or len(arrays["coef"]) < 1:
            raise ThresholdsError(f"{where}: expected at least one lag and one step of response")
        return cls(**arrays)


def checked_arrays(
    data: Mapping[str, Any], shapes: Mapping[str, tuple[int | None, ...]], where: str
) -> dict[str, Array]:
    """Each of ``shapes``' keys of a thresholds file's entry as a float array of that shape (None: any length),
    finite; ThresholdsError naming ``where`` and the key otherwise."""
    arrays = {}
    for key, shape in shapes.items():
        try:
            a = np.asarray(data[key], dtype=float)
        except (KeyError, TypeError, ValueError) as e:
            raise ThresholdsError(f"{where}.{key}: expected an array of numbers ({e!r})") from e
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
            raise ThresholdsError(f"{where}.{key}: expected shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise ThresholdsError(f"{where}.{key}: expected finite numbers")
        arrays[key] = a
    return arrays


def fit(clean: Array, order: int = ORDER) -> tuple[Array, Array, Array]:
    """The mean, autoregression ``A_1 .. A_order`` and ``W^-1`` of fault-free innovations ``(runs, steps, 2)``
    (:func:`~fdi.diagnoser.autoregression.fit_var`). Non-finite innovations (no measurement) count as the mean."""
    _, steps, d = clean.shape
    if steps <= 2 * order:
        raise ThresholdsError(f"glr: too few fault-free steps after the warm-up to fit {order} lags: {steps}")
    finite = np.isfinite(clean)
    mean = np.array([clean[..., c][finite[..., c]].mean() for c in range(d)])
    a, cov = fit_var(np.where(finite, clean - mean, 0.0), order)
    w_inv: Array = np.asarray(np.linalg.inv(cov + 1e-12 * np.eye(d)), dtype=float)
    return mean.astype(float), a, w_inv


def response(clean: Array, faulty: Sequence[Array]) -> Array:
    """The mean change per metre of offset, ``(window, 2, 2)``, from paired runs.

    ``clean`` ``(runs, window, 2)`` are the innovations from the onset on without the
    fault; ``faulty[a]`` the same runs' with a :data:`PROBE` offset in direction ``a``
    (x, then y).
    """
    return np.stack([(f - clean).mean(axis=0) / PROBE for f in faulty], axis=2)


class GlrState:
    """The test over ``(runs, robots)`` at once: the scalar detector holds one of (1, 1).

    ``models`` per robot must share the window and the order.
    """

    def __init__(self, models: Sequence[GlrModel], runs: int) -> None:
        window, order = models[0].window, models[0].order
        if any(m.window != window or m.order != order for m in models):
            raise ThresholdsError("glr: every robot's model needs the same window and order")
        self.window, self.order, self.runs = window, order, runs
        robots = len(models)
        self.mean = np.stack([m.mean for m in models])  # (R, 2)
        self.coef = np.stack([m.coef for m in models])  # (R, order, 2, 2)
        self.w_inv = np.stack([m.w_inv for m in models])  # (R, 2, 2)
        # Reversed and doubled, so that the slice [c : c + window] lines the age of every ring slot up.
        h = np.stack([m.whitened_response()[::-1] for m in models], axis=1)  # (window, R, 2, 2)
        f = np.stack([m.energy()[::-1] for m in models], axis=1)  # (window, R, 2)
        self._h2 = np.concatenate([h, h])
        self._half_over_f2 = 0.5 / np.maximum(np.concatenate([f, f]), 1e-12)
        self._past = np.zeros((runs, robots, order, 2))
        self._sums = np.zeros((runs, robots, window * 2))  # slot p, direction a at p * 2 + a
        #: Samples each (run, robot) still needs before its whitening has a past: the statistic is 0 until then.
        self._cold = np.full((runs, robots), order)
        self._t = 0

    def restart(self, which: Any = Ellipsis) -> None:
        """Forget the past of ``which`` (a (runs, robots) mask, or all): after a gap in the samples, or once a
        robot has settled from its start. The statistic is 0 again for the next ``order`` samples."""
        self._past[which] = 0.0
        self._sums[which] = 0.0
        self._cold[which] = self.order

    def push(self, innov: Array, signed: bool = False) -> tuple[Array, Array | None]:
        """One step's innovations ``(runs, robots, 2)`` (NaN: no measurement, counted as the mean).

        Returns the statistic ``(runs, robots)`` and, if ``signed``, the sign of the offset
        that gives it (+1 or -1), else None.
        """
        e = np.where(np.isfinite(innov), innov - self.mean, 0.0)
        w = e - np.einsum("rlcd,nrld->nrc", self.coef, self._past)
        v = np.einsum("rcd,nrd->rnc", self.w_inv, w)  # (R, N, 2)
        self._past[:, :, 1:] = self._past[:, :, :-1]
        self._past[:, :, 0] = e
        window = self.window
        slot = self._t % window
        self._sums[:, :, 2 * slot : 2 * slot + 2] = 0.0  # the onset now replaces the one a window ago
        c = (-self._t - 1) % window
        self._t += 1
        robots = self.mean.shape[0]
        # h[p]: the response at the age of slot p's onset, as (R, 2 channels, window * 2)
        h = self._h2[c : c + window].transpose(1, 2, 0, 3).reshape(robots, 2, 2 * window)
        self._sums += np.matmul(v, h).transpose(1, 0, 2)
        cold = self._cold > 0
        if cold.any():  # no onset before the past is known
            self._sums[cold] = 0.0
            self._cold[cold] -= 1
        scale = self._half_over_f2[c : c + window].transpose(1, 0, 2).reshape(robots, 2 * window)
        g = self._sums * self._sums * scale
        if not signed:
            stat: Array = g.max(axis=2)
            return stat, None
        best = g.argmax(axis=2)[..., None]
        stat = np.take_along_axis(g, best, axis=2)[..., 0]
        sign = np.where(np.take_along_axis(self._sums, best, axis=2)[..., 0] >= 0.0, 1.0, -1.0)
        return stat, sign
