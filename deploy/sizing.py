"""Sizing a plan before it starts: its memory and CPU from measured costs, against this machine.

Pure but for :meth:`Machine.here`. Each process of a deployment costs a fixed part and a part
per robot it carries or judges, in cores (at speed 1; a realtime run at speed ``s`` costs ``s``
times as much) and in MB resident. The figures are ``fdi bench``'s and ``benchmarks/host_fleet.py``'s,
measured on this project's 2-core machine (docs/scale.md has the runs):

============  ==============================  ==============================
process       one process per robot           robot hosts of K
============  ==============================  ==============================
robot         4 % and 51 MB each              (in a host)
host          (none)                          20 % + 0.06 % a robot; 50 MB + 0.1 MB a robot
diagnoser     5 % + 0.2 % a robot; 60 MB      18 % + 0.01 % a robot; 60 MB + 0.12 MB a robot
recorder      3 % + 0.13 % a robot; 60 MB     3.5 % + 0.03 % a robot; 60 MB + 0.1 MB a robot
router        2 % + 0.12 % a robot; 40 MB     1 % + 0.013 % a robot; 40 MB
fdi up        2 %; 70 MB                      2 %; 70 MB
============  ==============================  ==============================

A plan whose memory cannot fit in what the machine has available is refused before anything
starts (:func:`refuse_if_too_big`); one whose CPU will not keep real time is warned of
(:func:`warnings`); ``--robots-per-process auto`` picks the K this machine runs best
(:func:`auto_k`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Final

from fdi.errors import UserError

__all__ = ["AUTO", "Cost", "Estimate", "Machine", "auto_k", "estimate", "refuse_if_too_big", "warnings"]

#: What ``--robots-per-process`` and ``[deploy] robots_per_process`` take to let fdi up choose.
AUTO: Final = "auto"


@dataclass(frozen=True, slots=True)
class Cost:
    """A process's cost: ``cpu`` cores at speed 1 and ``mb`` MB resident, fixed and per robot."""

    cpu: float
    mb: float
    cpu_per_robot: float = 0.0
    mb_per_robot: float = 0.0

    def of(self, robots: int) -> tuple[float, float]:
        """(cores, MB) for ``robots`` robots."""
        return self.cpu + self.cpu_per_robot * robots, self.mb + self.mb_per_robot * robots


#: Measured costs (module docstring), by process and by how the robots run (one per process, or hosts).
ROBOT: Final = Cost(0.04, 51.0)
HOST: Final = Cost(0.20, 50.0, 0.0006, 0.1)
SERVICES: Final = {
    "one per process": {"diagnoser": Cost(0.05, 60.0, 0.002, 0.12), "recorder": Cost(0.03, 60.0, 0.0013, 0.1),
                        "router": Cost(0.02, 40.0, 0.0012), "fdi up": Cost(0.02, 70.0)},
    "hosts": {"diagnoser": Cost(0.18, 60.0, 0.0001, 0.12), "recorder": Cost(0.035, 60.0, 0.0003, 0.1),
              "router": Cost(0.01, 40.0, 0.00013), "fdi up": Cost(0.02, 70.0)},
}  # fmt: skip
#: The most of a core one host may use: beyond, its steps fall behind its clock (it is one thread).
HOST_CORE_SHARE: Final = 0.6
#: The share of the machine's cores a plan may use and still keep real time (measured: a 750-star at 159 % of
#: the two cores ran clean, a 2,000-star at an estimated 250 % did not).
CPU_SHARE: Final = 0.95


@dataclass(frozen=True, slots=True)
class Machine:
    """What this machine offers: cores this process may run on, and memory available (MB)."""

    cores: int
    memory_mb: float

    @classmethod
    def here(cls) -> Machine:
        """This machine, read now (``/proc/meminfo``'s MemAvailable; the CPU affinity's cores)."""
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:  # not on Linux
            cores = os.cpu_count() or 1
        available = math.inf
        try:
            with open("/proc/meminfo") as f:
                for line in f:
                    if line.startswith("MemAvailable:"):
                        available = int(line.split()[1]) / 1024
                        break
        except OSError:
            pass
        return cls(cores, available)

    def describe(self) -> str:
        mem = f"{self.memory_mb / 1024:.1f} GB available" if math.isfinite(self.memory_mb) else "memory unknown"
        return f"{self.cores} cores, {mem}"


@dataclass(frozen=True, slots=True)
class Estimate:
    """A plan's cost: its robots, K robots to a process, its processes, cores (at its speed) and MB."""

    robots: int
    k: int
    processes: int
    cpu: float
    memory_mb: float
    #: The cores the busiest host uses (0 at one process per robot).
    host_cpu: float = 0.0

    def describe(self) -> str:
        how = "one process per robot" if self.k == 1 else f"{-(-self.robots // self.k)} hosts of up to {self.k}"
        return (f"{self.robots} robots, {how}: {self.processes} processes, about {self.cpu:.1f} cores and "
                f"{_size(self.memory_mb)}")  # fmt: skip


def _size(mb: float) -> str:
    return f"{mb / 1024:.1f} GB" if mb >= 1024 else f"{mb:.0f} MB"


def estimate(robots: int, k: int, speed: float = 1.0, diagnosers: int = 1, routers: int = 1) -> Estimate:
    """The cost of ``robots`` robots at ``k`` to a process (1: one each), run at ``speed``, with its services."""
    k = max(1, min(k, robots))
    services = SERVICES["one per process" if k == 1 else "hosts"]
    cpu = mb = 0.0
    processes = 0
    host_cpu = 0.0
    if k == 1:
        cpu, mb, processes = ROBOT.cpu * robots, ROBOT.mb * robots, robots
    else:
        hosts = -(-robots // k)
        size = -(-robots // hosts)  # nearly equal parts (Scenario.hosts)
        per_cpu, per_mb = HOST.of(size)
        cpu, mb, processes, host_cpu = per_cpu * hosts, per_mb * hosts, hosts, per_cpu * speed
    for name, count in (("diagnoser", diagnosers), ("recorder", 1), ("router", routers), ("fdi up", 1)):
        c, m = services[name].of(robots)
        cpu, mb, processes = cpu + c * count, mb + m * count, processes + count
    return Estimate(robots, k, processes, cpu * speed, mb, host_cpu)


def auto_k(robots: int, machine: Machine, speed: float = 1.0) -> int:
    """The robots per process this machine runs best: one process per robot while that keeps real time (the
    mission's picture), else as few hosts as keep each under :data:`HOST_CORE_SHARE` of a core, and at least
    one per core."""
    if robots <= 1 or fits(estimate(robots, 1, speed), machine):
        return 1
    per_host = max(1, int((HOST_CORE_SHARE / speed - HOST.cpu) / HOST.cpu_per_robot))
    hosts = max(-(-robots // per_host), min(machine.cores, robots))
    return -(-robots // hosts)


def fits(e: Estimate, machine: Machine) -> bool:
    """Whether ``e`` fits the machine's memory and keeps within :data:`CPU_SHARE` of its cores."""
    return e.memory_mb <= machine.memory_mb and e.cpu <= CPU_SHARE * machine.cores


def refuse_if_too_big(e: Estimate, machine: Machine, speed: float = 1.0) -> None:
    """Refuse (naming ``--robots-per-process``) a plan whose memory is more than the machine has available."""
    if e.memory_mb <= machine.memory_mb:
        return
    k = auto_k(e.robots, machine, speed)
    better = estimate(e.robots, k, speed)
    raise UserError(
        f"--robots-per-process: {e.describe()}; this machine has {machine.describe()}: "
        f"--robots-per-process {k} (or auto) needs about {_size(better.memory_mb)}"
    )


def warnings(e: Estimate, machine: Machine, speed: float = 1.0) -> list[str]:
    """What to tell the user before a plan starts that will not keep real time here (empty: nothing)."""
    out = []
    if e.cpu > CPU_SHARE * machine.cores:
        k = auto_k(e.robots, machine, speed)
        fix = f"--robots-per-process {k} (auto), " if k != e.k else ""
        out.append(
            f"{e.describe()} at speed {speed:g}, on {machine.cores} cores: it will not keep real time here "
            f"(expect an overload); {fix}fewer robots or a lower --speed"
        )
    if e.host_cpu > 1.0:
        out.append(
            f"a host of {e.k} robots needs about {e.host_cpu:.1f} cores at speed {speed:g}, and runs on one: "
            "smaller hosts (--robots-per-process)"
        )
    return out
