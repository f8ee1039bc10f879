"""Signature table: derived from the graph, equal to its reachability closure."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.diagnoser.signatures import SignatureTable, reachability

CHAIN = ((0, 0, 0), (1, 0, 0), (0, 1, 0))


@st.composite
def graphs(draw: st.DrawFn, max_n: int = 7) -> list[list[int]]:
    n = draw(st.integers(1, max_n))
    a = [[0 if i == j else draw(st.integers(0, 1)) for j in range(n)] for i in range(n)]
    return a


def closure(a: list[list[int]]) -> np.ndarray:
    """Reachability by boolean matrix powers: independent of the BFS under test."""
    n = len(a)
    flow = np.array(a, dtype=int).T  # flow[j][i] = 1: j -> i
    reach = np.eye(n, dtype=int)
    for _ in range(n):
        reach = ((reach + reach @ flow) > 0).astype(int)
    return reach


def test_chain_is_the_papers_table_1() -> None:
    table = SignatureTable.from_adjacency(("m", "s1", "s2"), CHAIN)
    assert table.as_dict() == {"m": [1, 1, 1], "s1": [0, 1, 1], "s2": [0, 0, 1]}
    assert table.isolability()["sensor_faults_isolable"] is True
    assert table.isolability()["actuator_faults_isolable"] is True


@given(graphs())
@settings(max_examples=200, deadline=None)
def test_table_is_the_reachability_closure(a: list[list[int]]) -> None:
    np.testing.assert_array_equal(np.array(reachability(a)), closure(a))


@given(graphs(), st.data())
@settings(max_examples=200, deadline=None)
def test_adding_an_edge_never_removes_a_signature_entry(a: list[list[int]], data: st.DataObject) -> None:
    n = len(a)
    if n < 2:
        return
    i = data.draw(st.integers(0, n - 1))
    j = data.draw(st.integers(0, n - 1).filter(lambda x: x != i))
    b = [row[:] for row in a]
    b[i][j] = 1
    before, after = np.array(reachability(a)), np.array(reachability(b))
    assert np.all(after >= before)


@given(graphs())
@settings(max_examples=200, deadline=None)
def test_distinct_reference_columns_isolate_actuator_faults(a: list[list[int]]) -> None:
    ids = tuple(f"r{i}" for i in range(len(a)))
    table = SignatureTable.from_adjacency(ids, a)
    distinct = len(set(table.reference)) == len(ids)
    assert table.isolability()["actuator_faults_isolable"] is distinct
    # Innovations are local: sensor faults are always isolable.
    assert table.isolability()["sensor_faults_isolable"] is True
    for j, r in enumerate(ids):
        m = table.match(table.reference[j], table.innovation(j))
        assert m.isolated == r and m.distance == 0


def test_ring_reference_signatures_coincide_but_innovations_isolate() -> None:
    ring = ((0, 0, 1), (1, 0, 0), (0, 1, 0))
    table = SignatureTable.from_adjacency(("a", "b", "c"), ring)
    assert set(table.reference) == {(1, 1, 1)}
    assert table.isolability()["reference_indistinct"] == [["a", "b", "c"]]
    assert table.match((1, 1, 1), (0, 1, 0)).isolated == "b"
    amb = table.match((1, 1, 1), (0, 0, 0))
    assert amb.isolated is None and set(amb.candidates) == {"a", "b", "c"}


def test_inexact_pattern_gives_nearest_candidates() -> None:
    table = SignatureTable.from_adjacency(("m", "s1", "s2"), CHAIN)
    # Master fault seen only at the master (weak propagation, communicated coupling).
    m = table.match((1, 0, 0), (1, 0, 0))
    assert m.isolated is None and m.candidates == ("m",) and m.distance == 2
    # Actuator fault at s1: reference pattern only.
    assert table.match((0, 1, 1), (0, 0, 0)).isolated == "s1"


def test_cover_names_who_explains_the_reference_alarms_the_isolated_robots_leave() -> None:
    chain = SignatureTable.from_adjacency(("m", "s1", "s2"), [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert chain.reach("s1") == frozenset({"s1", "s2"})
    # s1 and s2 fired, nobody isolated: m or s1 explains them; s1 fired itself, m has not fired yet.
    c = chain.cover(["s1", "s2"], [], ["s1", "s2"])
    assert (c.unexplained, c.covering, c.source, c.upstream_silent) == ({"s1", "s2"}, ("m", "s1"), "s1", True)
    assert chain.cover(["s1", "s2"], [], ["m", "s1", "s2"]).upstream_silent is False
    # m isolated by its innovation: everything downstream of it is explained.
    assert chain.cover(["m", "s1", "s2"], ["m"], ["m", "s1", "s2"]).unexplained == frozenset()
    # A star's two leaves: only the centre covers both, and neither leaf alone is the source.
    star = SignatureTable.from_adjacency(("m", "a", "b"), [[0, 0, 0], [1, 0, 0], [1, 0, 0]])
    c = star.cover(["a", "b"], [], ["a", "b"])
    assert c.covering == ("m",) and c.source is None
