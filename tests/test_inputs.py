"""Every input is linear in the fleet, or refused up front; every bad one is a one-line ``fdi: error:``.

The graph is kept as in-neighbour lists (N + E), the signature table as the graph with each robot's reach
searched when it is asked for: a 100,000-robot ring generates and loads in seconds, where an N x N
matrix would hold 10^10 values.
"""

from __future__ import annotations

import os
import re
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from fdi.base.fleets import fleet_toml
from fdi.base.loader import load, loads
from fdi.cli import main as cli_main
from fdi.diagnoser.signatures import DENSE_TABLE_UP_TO, SignatureTable
from fdi.diagnoser.summary import summarize

from .helpers import PAPER, ROOT, fdi

#: Memory ``fdi generate ring 100000`` must fit in (the issue's bound: 2 GB), as an address-space limit.
GENERATE_LIMIT = 2 * 2**30


def _limited() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (GENERATE_LIMIT, GENERATE_LIMIT))


@pytest.mark.slow  # 10 s: in make test, not in make test-fast
def test_a_ring_of_100000_generates_and_loads_within_2_gb(tmp_path: Path) -> None:
    out = tmp_path / "ring.toml"
    proc = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "generate", "ring", "100000", "-o", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120, preexec_fn=_limited,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    ring = load(out)
    assert len(ring.ids) == 100_000 and len(ring.edges) == 100_000
    assert ring.in_neighbours("m") == ("r99999",) and ring.in_neighbours("r5") == ("r4",)


def test_the_table_of_a_big_star_is_searched_only_where_asked() -> None:
    star = loads(fleet_toml(load(PAPER).as_dict(), "star", 5000))
    table = SignatureTable.from_inputs(star.ids, star.inputs)
    assert table.reach("r7") == {"r7"} and len(table.reach("m")) == 5000
    assert table.reaches("m", "r4999") and not table.reaches("r1", "r2")
    # A fault on r7: its own reference and innovation fire; the match is exact without an N x N row.
    n = len(star.ids)
    ref = tuple(1 if i == 7 else 0 for i in range(n))
    assert table.match(ref, ref).isolated == "r7"
    summary = summarize(table, star.faults, (), ())
    assert summary["signature_table"] == {} and summary["signature_sizes"]["m"] == 5000
    assert n > DENSE_TABLE_UP_TO


@pytest.mark.parametrize("topology", ["chain", "star", "tree", "ring"])
def test_the_sparse_table_matches_as_the_dense_one(topology: str) -> None:
    scenario = loads(fleet_toml(load(PAPER).as_dict(), topology, 9))
    table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    hypotheses = table.hypotheses()
    n = len(scenario.ids)
    for h in hypotheses:
        for unknown in (frozenset(), frozenset({1, 4})):
            m = table.match(h.pattern[:n], h.pattern[n:], unknown)
            # the dense count, as the table's rows and the fired bits say
            known = [i >= n or i not in unknown for i in range(2 * n)]
            scored = [(sum(a != b for a, b, ok in zip(g.pattern, h.pattern, known, strict=True) if ok), g.robot)
                      for g in hypotheses]  # fmt: skip
            best = min(d for d, _ in scored)
            assert m.distance == best
            assert m.candidates == tuple(dict.fromkeys(r for d, r in scored if d == best))


def _fdi_here(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``fdi ARGS`` in this process (its CLI's ``main``, the error handling the command line has): exit code, stderr.

    A traceback would escape ``main`` and fail the test; no process start per input.
    """
    capsys.readouterr()
    code = cli_main(list(args))
    return code, capsys.readouterr().err


#: Each bad input, and what its one-line error must say.
BAD_SCENARIOS = {
    "a self-loop": ('[graph]\nedges = [["m", "m"]]\n', r"graph\.edges\[0\]: expected two different robots"),
    "a self-loop in the matrix": ("[graph]\nadjacency = [[1, 0], [1, 0]]\n", r"graph\.adjacency\[0\]\[0\]"),
    "a te of 0": ("te = 0\n", r"te: expected a number > 0, got 0"),
    "a negative duration": ("duration = -3.0\n", r"duration: expected a number > 0, got -3"),
    "0 robots": ("robots = []\n", r"robots: expected at least one"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENARIOS))
def test_a_bad_scenario_is_one_line_naming_its_key(
    tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    text, message = BAD_SCENARIOS[case]
    robots = "" if case == "0 robots" else '[[robots]]\nid = "m"\n[[robots]]\nid = "s1"\n'
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n' + text + robots)
    code, stderr = _fdi_here(capsys, "sim", str(bad))
    assert code == 2, stderr
    (line,) = stderr.strip().splitlines()
    assert line.startswith(f"fdi: error: {bad}: ")
    assert re.search(message, line), line


@pytest.mark.parametrize("command", ["diagnose", "plot", "export"])
def test_random_bytes_as_a_recording_are_one_line(
    tmp_path: Path, command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    magic = tmp_path / "magic.mcap"  # MCAP's magic, then noise: it gets past the first check
    magic.write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    for f in (junk, magic):
        args = [command, str(f), *(["-o", str(tmp_path / "out")] if command != "diagnose" else [])]
        code, stderr = _fdi_here(capsys, *args)
        assert code == 2, stderr
        (line,) = stderr.strip().splitlines()
        assert line.startswith(f"fdi: error: {f}: "), line


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("star", "0"), "robots: expected at least 1 robot for a star, got 0"),
        (("ring", "1"), "robots: expected at least 2 robots for a ring"),
    ],
)
def test_a_fleet_too_small_to_generate_is_named(args: tuple[str, str], message: str) -> None:
    proc = fdi("generate", *args, check=False)
    assert proc.returncode == 2 and proc.stderr.strip() == f"fdi: error: {message}" + (
        ", got 1" if "ring" in args else ""
    )


def test_a_fault_after_the_end_is_warned_of(tmp_path: Path, paper_thresholds_file: Path) -> None:
    short = tmp_path / "short.toml"
    short.write_text(load(PAPER).replace(duration=10.0).to_toml())  # the paper's offset starts at 15 s
    proc = fdi("sim", str(short), "--json", "--thresholds", str(paper_thresholds_file))
    assert "the offset fault on m starts at t = 15 s, at or after the run's end (duration = 10 s)" in proc.stderr
    ok = fdi("sim", str(PAPER), "--json", "--thresholds", str(paper_thresholds_file))
    assert "after the run's end" not in ok.stderr
