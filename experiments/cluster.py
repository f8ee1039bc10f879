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

A :class:`ShardStore` keeps each finished shard's result on disk as it comes back, so
an interrupted experiment goes on with ``--resume`` from those. A shard is found again
by what computed it (its function, the common inputs, the shard itself), so a changed
scenario or threshold never takes an old result.

A real deployment (``fdi sweep --backend deploy``) uses every core of its machine, so
its shards ask for the worker resource :data:`DEPLOY_RESOURCE`, which one worker per
machine holds: deployments never share a machine, and their timings stay comparable.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import pickle
import shutil
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from fdi.errors import UserError

__all__ = ["DEPLOY_RESOURCE", "INSTALL", "MIN_SHARD", "Cluster", "ClusterSpec", "ShardStore", "require_dask"]

log = logging.getLogger("fdi.cluster")

#: The fewest runs worth a shard of their own (``Cluster.shard_size``).
MIN_SHARD = 100
#: How many times shards whose inputs died with a worker are sent again (with a new copy of the inputs).
LOST_RETRIES = 3
#: What to install for ``--workers`` and ``--scheduler``.
INSTALL = "pip install 'fdi-fleet[cluster]' (dask.distributed)"
#: The worker resource a real deployment's shard asks for; one worker per machine holds one.
DEPLOY_RESOURCE = "fdi-deploy"


def require_dask(what: str) -> None:
    """Import dask.distributed, or raise a :class:`UserError` that says ``what`` needs it and how to get it."""
    try:
        import distributed  # noqa: F401
    except ImportError as e:
        raise UserError(f"{what} needs dask.distributed, which is not installed ({e}): {INSTALL}") from None


@dataclass(frozen=True, slots=True)
class ClusterSpec:
    """Where an experiment's shards run: ``workers`` local processes, or the cluster at ``scheduler``.

    ``resume``: take the shards finished by an interrupted run of the same experiment.
    """

    workers: int | None = None
    scheduler: str | None = None
    resume: bool = False

    def __post_init__(self) -> None:
        if self.workers is not None and self.scheduler is not None:
            raise UserError("--workers and --scheduler: one or the other (a local cluster, or an existing one)")
        if self.workers is not None and self.workers < 1:
            raise UserError(f"--workers: expected a whole number >= 1, got {self.workers}")
        if self.scheduler is not None and "://" not in self.scheduler:
            raise UserError(f"--scheduler: expected an address such as tcp://HOST:8786, got {self.scheduler!r}")

    @property
    def where(self) -> str:
        if self.workers is None:
            return f"the cluster at {self.scheduler}"
        return f"{self.workers} local worker{'s' if self.workers != 1 else ''}"


class ShardStore:
    """Finished shards' results in ``folder``, one file each, so that ``--resume`` need not run them again.

    A result is stored under a digest of what computed it: the function's name, the
    common inputs and the shard. Results are read back only when ``resume`` is true;
    a fresh run writes over them. The files are pickles: resume only from a folder
    this program wrote.
    """

    def __init__(self, folder: Path, resume: bool = False) -> None:
        self.folder = folder
        self.resume = resume
        self.reused = 0

    def keys(self, fn: Callable[..., Any], common: Sequence[Any], shards: Sequence[Any]) -> list[str]:
        """Each shard's key: a digest of ``fn``, ``common`` and the shard."""
        head = hashlib.sha256(f"{fn.__module__}.{fn.__qualname__}".encode())
        head.update(pickle.dumps(list(common), protocol=5))
        out = []
        for shard in shards:
            h = head.copy()
            h.update(pickle.dumps(shard, protocol=5))
            out.append(h.hexdigest()[:24])
        return out

    def get(self, key: str) -> tuple[bool, Any]:
        """``(True, result)`` for a shard finished before (when resuming), else ``(False, None)``."""
        path = self.folder / f"{key}.pkl"
        if not self.resume or not path.exists():
            return False, None
        try:
            return True, pickle.loads(path.read_bytes())
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as e:
            log.warning("%s: not a finished shard (%s): run again", path, e)
            return False, None

    def put(self, key: str, result: Any) -> None:
        """Keep ``result`` (written whole or not at all: an interrupt leaves no half file)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{key}.pkl"
        part = path.with_suffix(f".part-{os.getpid()}")
        part.write_bytes(pickle.dumps(result, protocol=5))
        os.replace(part, path)

    def clear(self) -> None:
        """Forget every shard: the experiment is finished and its output written."""
        shutil.rmtree(self.folder, ignore_errors=True)


class Cluster:
    """A dask client for one experiment (``with Cluster(spec) as cluster: cluster.map(...)``)."""

    def __init__(self, spec: ClusterSpec, store: ShardStore | None = None) -> None:
        require_dask("--workers" if spec.workers is not None else "--scheduler")
        self.spec = spec
        self.store = store
        self.client: Any = None
        self._local: Any = None

    def __enter__(self) -> Cluster:
        from distributed import Client, LocalCluster

        logging.getLogger("distributed").setLevel(logging.WARNING)  # its scheduler's news, not the experiment's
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

    def hosts(self) -> dict[str, list[str]]:
        """The workers' addresses by the host they run on."""
        out: dict[str, list[str]] = {}
        for address, info in sorted(self.client.scheduler_info().get("workers", {}).items()):
            out.setdefault(str(info.get("host", address)), []).append(address)
        return out

    def one_deployment_per_host(self) -> int:
        """Make sure one worker per machine, and no more, holds :data:`DEPLOY_RESOURCE`; the machines that can deploy.

        A local cluster's first worker is given it (its workers share this machine). An
        existing cluster's workers must have been started with it, one per machine.
        """
        workers = self.client.scheduler_info().get("workers", {})
        if self._local is not None:
            first = min(workers)
            self.client.run(_hold_deploy_resource, workers=[first])
            sys.stderr.write(f"fdi: the {len(workers)} local workers share this machine: one deployment at a time\n")
            return 1
        holders: dict[str, list[str]] = {}
        for address, info in workers.items():
            if info.get("resources", {}).get(DEPLOY_RESOURCE, 0) >= 1:
                holders.setdefault(str(info.get("host", address)), []).append(address)
        start = f"dask worker {self.spec.scheduler} --nworkers 1 --resources {DEPLOY_RESOURCE}=1"
        if not holders:
            raise UserError(
                f"--scheduler {self.spec.scheduler}: no worker may run a deployment: start one worker per machine "
                f"with the resource {DEPLOY_RESOURCE}=1 ({start})"
            )
        shared = {host: addrs for host, addrs in holders.items() if len(addrs) > 1}
        if shared:
            host, addrs = next(iter(shared.items()))
            raise UserError(
                f"--scheduler {self.spec.scheduler}: {len(addrs)} workers on {host} hold {DEPLOY_RESOURCE}: "
                f"their deployments would share its cores; give it to one worker per machine ({start})"
            )
        return len(holders)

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
        resources: dict[str, float] | None = None,
    ) -> list[Any]:
        """``[fn(*common, shard) for shard in shards]`` on the cluster, in shard order.

        ``common`` (the scenario, the thresholds) is sent once to every worker.
        ``on_done(i, result)`` is called in this process as each shard finishes, in
        the order they finish (first those the store had, when resuming). A shard
        asks its worker for ``resources`` (dask's worker resources).
        """
        from distributed import as_completed

        results: list[Any] = [None] * len(shards)
        keys = self.store.keys(fn, common, shards) if self.store is not None else []
        todo = list(range(len(shards)))
        if self.store is not None:
            todo = []
            for i, key in enumerate(keys):
                found, result = self.store.get(key)
                if found:
                    results[i] = result
                    self.store.reused += 1
                    if on_done is not None:
                        on_done(i, result)
                else:
                    todo.append(i)
            if len(todo) < len(shards):
                sys.stderr.write(f"fdi: resuming {name}: {len(shards) - len(todo)} of {len(shards)} shards "
                                 f"finished before ({self.store.folder})\n")  # fmt: skip
        for attempt in range(1 + LOST_RETRIES):
            if not todo:
                break
            # Every worker gets the common inputs; a worker that dies takes its copy with it, and the shards that
            # needed only that copy are cancelled ("lost dependencies"): they are sent again with a new copy.
            shared = self.client.scatter(list(common), broadcast=True) if common else []
            call = uuid.uuid4().hex[:12]  # each call's keys its own: a key reused would take an old call's result
            futures = [
                self.client.submit(fn, *shared, shards[i], key=f"{name}-{call}-{i}", pure=False, resources=resources)
                for i in todo
            ]
            index = {f.key: i for f, i in zip(futures, todo, strict=True)}
            lost = []
            for future in as_completed(futures):
                i = index[future.key]
                if future.cancelled() and attempt < LOST_RETRIES:
                    lost.append(i)
                    continue
                results[i] = future.result()
                if self.store is not None:
                    self.store.put(keys[i], results[i])
                if on_done is not None:
                    on_done(i, results[i])
            if lost:
                sys.stderr.write(f"fdi: {len(lost)} {name} shards lost their inputs with a worker: sent again\n")
            todo = sorted(lost)
        return results

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        if self.client is not None:
            self.client.close()
        if self._local is not None:
            self._local.close()


async def _hold_deploy_resource(dask_worker: Any) -> None:
    """Run on one worker (``Client.run``): it now holds :data:`DEPLOY_RESOURCE`."""
    await dask_worker.set_resources(**{DEPLOY_RESOURCE: 1})
