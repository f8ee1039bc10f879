"""Experiments sharded on dask.distributed: ``--workers N`` (a local cluster) or ``--scheduler ADDRESS``.

An experiment that runs on a cluster is cut into **shards**, each a pure function of
its parameters and its seeds that returns a small result; :meth:`Cluster.map` submits
them, reports each one done, and gives the results back in shard order, so the
experiment merges them in a fixed order and its figures do not depend on how many
workers ran them, or in which order they finished. dask does the rest: it places the
shards on the workers, and runs again on another worker the shards of a worker that
dies. The scenario and the thresholds travel once to every worker (``scatter``).

``--workers N`` starts a local cluster of N worker processes, one thread each, on
127.0.0.1, for the life of the command; ``--scheduler tcp://HOST:8786`` uses one that
dask's own ``dask scheduler`` and ``dask worker`` commands started. Without either,
nothing here runs and dask is not imported. dask.distributed is the optional extra
``fdi-fleet[cluster]``.
"""

from __future__ import annotations

import logging
import math
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from fdi.errors import UserError

__all__ = ["INSTALL", "MIN_SHARD", "Cluster", "ClusterSpec", "require_dask"]

log = logging.getLogger("fdi.cluster")

#: The fewest runs worth a shard of their own (``Cluster.shard_size``).
MIN_SHARD = 100
#: What to install for ``--workers`` and ``--scheduler``.
INSTALL = "pip install 'fdi-fleet[cluster]' (dask.distributed)"


def require_dask(what: str) -> None:
    """Import dask.distributed, or raise a :class:`UserError` that says ``what`` needs it and how to get it."""
    try:
        import distributed  # noqa: F401
    except ImportError as e:
        raise UserError(f"{what} needs dask.distributed, which is not installed ({e}): {INSTALL}") from None


@dataclass(frozen=True, slots=True)
class ClusterSpec:
    """Where an experiment's shards run: ``workers`` local processes, or the cluster at ``scheduler``."""

    workers: int | None = None
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.scheduler is not None:
            raise UserError("--workers and --scheduler: one or the other (a local cluster, or an existing one)")
        if self.workers is not None and self.workers < 1:
            raise UserError(f"--workers: expected a whole number >= 1, got {self.workers}")
        if self.scheduler is not None and "://" not in self.scheduler:
            raise UserError(f"--scheduler: expected an address such as tcp://HOST:8786, got {self.scheduler!r}")

    @property
    def where(self) -> str:
        return f"{self.workers} local workers" if self.workers is not None else f"the cluster at {self.scheduler}"


class Cluster:
    """A dask client for one experiment (``with Cluster(spec) as cluster: cluster.map(...)``)."""

    def __init__(self, spec: ClusterSpec) -> None:
        require_dask("--workers" if spec.workers is not None else "--scheduler")
        self.spec = spec
        self.client: Any = None
        self._local: Any = None

    def __enter__(self) -> Cluster:
        from distributed import Client, LocalCluster

        if self.spec.workers is not None:
            self._local = LocalCluster(
                n_workers=self.spec.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address="127.0.0.1:0", silence_logs=logging.WARNING,
            )  # fmt: skip
            self.client = Client(self._local)
        else:
            try:
                self.client = Client(self.spec.scheduler, timeout="20s")
            except OSError as e:
                raise UserError(f"--scheduler {self.spec.scheduler}: cannot reach it ({e})") from None
        sys.stderr.write(f"fdi: {self.spec.where}: {self.workers()} workers, dashboard {self.client.dashboard_link}\n")
        return self

    def workers(self) -> int:
        """Workers the cluster has now."""
        return len(self.client.scheduler_info().get("workers", {}))

    def shard_size(self, items: int, largest: int) -> int:
        """Items per shard: two shards per worker at least, none under :data:`MIN_SHARD` (nor over ``largest``).

        A shard has a fixed cost (the batch steps every run at once: about 1 ms a step
        for the paper fleet, measured), so shards much smaller than that cost lose more
        than the workers gain.
        """
        return min(largest, max(MIN_SHARD, math.ceil(items / (2 * max(1, self.workers())))))

    def map(
        self,
        fn: Callable[..., Any],
        shards: Sequence[Any],
        common: Sequence[Any] = (),
        on_done: Callable[[int, Any], None] | None = None,
        name: str = "shard",
    ) -> list[Any]:
        """``[fn(*common, shard) for shard in shards]`` on the cluster, in shard order.

        ``common`` (the scenario, the thresholds) is sent once to every worker.
        ``on_done(i, result)`` is called in this process as each shard finishes, in
        the order they finish.
        """
        from distributed import as_completed

        shared = self.client.scatter(list(common), broadcast=True) if common else []
        call = uuid.uuid4().hex[:12]  # each call's keys its own: a key reused would take an old call's result
        futures = [
            self.client.submit(fn, *shared, shard, key=f"{name}-{call}-{i}", pure=False)
            for i, shard in enumerate(shards)
        ]
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(futures)
        for future in as_completed(futures):
            i = index[future.key]
            results[i] = future.result()
            if on_done is not None:
                on_done(i, results[i])
        return results

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if self.client is not None:
            self.client.close()
        if self._local is not None:
            self._local.close()
