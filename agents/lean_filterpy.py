"""filterpy's ``ExtendedKalmanFilter`` without the rest of filterpy, and without scipy.

``import filterpy.kalman`` imports every filter filterpy has, and with them
``scipy.linalg`` and ``scipy.stats``: 72 MB of a robot process's 100 MB before it
opens its Zenoh session (measured: numpy and zenoh 29.5 MB; with scipy.linalg 56
MB; with scipy.stats 100 MB). The robot needs one class, whose module
(``filterpy/kalman/EKF.py``) imports ``scipy.linalg`` for ``inv``,
``filterpy.stats`` for ``logpdf`` (its ``likelihood`` property) and two helpers
of ``filterpy.common``.

:func:`extended_kalman_filter` loads just that module, from filterpy's own file:
the packages around it are entered as bare package objects so their
``__init__`` files (which import everything) do not run, ``filterpy.stats``
is a stand-in whose ``logpdf`` imports the real one when called, and
``scipy.linalg`` a stand-in whose ``inv`` is numpy's. The stand-ins are removed
from ``sys.modules`` again at once, so anything imported later (a test that uses
scipy, the rest of filterpy) gets the real modules, and ``filterpy.kalman.EKF``
stays the module the real ``filterpy.kalman`` package then reuses. If filterpy
or scipy is already imported, or anything goes wrong, it imports filterpy the
ordinary way.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["extended_kalman_filter"]

log = logging.getLogger(__name__)


def _lean() -> type[Any]:
    spec = importlib.util.find_spec("filterpy")
    if spec is None or spec.origin is None:
        raise ImportError("filterpy is not installed")
    root = Path(spec.origin).parent
    entered: list[str] = []

    def enter(name: str, module: types.ModuleType) -> types.ModuleType:
        sys.modules[name] = module
        entered.append(name)
        return module

    def package(name: str, path: Path) -> types.ModuleType:
        module = types.ModuleType(name)
        module.__path__ = [str(path)]
        return enter(name, module)

    try:
        package("filterpy", root)
        common = package("filterpy.common", root / "common")
        helpers = importlib.import_module("filterpy.common.helpers")  # numpy only
        common.pretty_str = helpers.pretty_str  # type: ignore[attr-defined]
        common.reshape_z = helpers.reshape_z  # type: ignore[attr-defined]
        stats = enter("filterpy.stats", types.ModuleType("filterpy.stats"))

        def logpdf(*args: Any, **kwargs: Any) -> Any:
            from filterpy.stats.stats import logpdf as real

            return real(*args, **kwargs)

        stats.logpdf = logpdf  # type: ignore[attr-defined]
        linalg = enter("scipy.linalg", types.ModuleType("scipy.linalg"))
        linalg.inv = np.linalg.inv  # type: ignore[attr-defined]
        scipy = enter("scipy", types.ModuleType("scipy"))
        scipy.linalg = linalg  # type: ignore[attr-defined]
        package("filterpy.kalman", root / "kalman")
        ekf = importlib.import_module("filterpy.kalman.EKF")
        cls: type[Any] = ekf.ExtendedKalmanFilter
        return cls
    finally:
        for name in entered:
            sys.modules.pop(name, None)


def extended_kalman_filter() -> type[Any]:
    """filterpy's ``ExtendedKalmanFilter`` class, imported as lightly as it can be (see the module notes)."""
    if any(name == "scipy" or name.startswith(("scipy.", "filterpy")) for name in sys.modules):
        from filterpy.kalman import ExtendedKalmanFilter

        return ExtendedKalmanFilter  # type: ignore[no-any-return]
    try:
        return _lean()
    except Exception as e:  # any surprise in filterpy's layout: the ordinary, heavier import
        log.warning("importing filterpy the ordinary way (%s: %s)", type(e).__name__, e)
        for name in [n for n in sys.modules if n == "filterpy" or n.startswith("filterpy.")]:
            del sys.modules[name]
        from filterpy.kalman import ExtendedKalmanFilter

        return ExtendedKalmanFilter  # type: ignore[no-any-return]
