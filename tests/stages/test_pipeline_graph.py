"""Unit tests for the stage graph's ordering (``topological`` in fieldeval/stages/graph.py,
re-exported by fieldeval.pipeline): every stage after its inputs, ties kept in the given
order, cycles and unknown inputs refused by name."""

from __future__ import annotations

import dataclasses

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fieldeval.stages import STAGES
from fieldeval.stages.graph import Stage, stage, topological


@stage(version=1)
def _template() -> dict:
    return {}


def node(name: str, *inputs: str) -> Stage:
    """A stage named ``name`` that needs ``inputs`` (the graph reads only names and inputs)."""
    return dataclasses.replace(_template, name=name, inputs=tuple(inputs))


def names(stages: list[Stage]) -> list[str]:
    return [s.name for s in stages]


def test_inputs_come_first():
    got = names(topological([node("c", "b"), node("b", "a"), node("a")]))
    assert got == ["a", "b", "c"]


def test_ties_keep_the_given_order():
    assert names(topological([node("z"), node("x"), node("y")])) == ["z", "x", "y"]
    # d needs a; b and c are free: each stage is placed as soon as it is reached
    assert names(topological([node("d", "a"), node("b"), node("a"), node("c")])) == ["a", "d", "b", "c"]


def test_cycle_is_refused_with_its_trail():
    with pytest.raises(ValueError, match=r"stage cycle: a -> b -> c -> a"):
        topological([node("a", "b"), node("b", "c"), node("c", "a")])


def test_self_loop_is_a_cycle():
    with pytest.raises(ValueError, match=r"stage cycle: a -> a"):
        topological([node("a", "a")])


def test_unknown_input_is_refused_by_name():
    with pytest.raises(ValueError, match=r"stage b needs unknown input 'nope'"):
        topological([node("a"), node("b", "a", "nope")])


def test_decorator_reads_inputs_from_the_signature():
    @stage(version=3, sections=("rig",))
    def later(earlier: dict, log, cfg) -> dict:
        return {}

    assert (later.name, later.version, later.sections, later.inputs) == ("later", 3, ("rig",), ("earlier",))


def test_default_graph_is_already_in_order():
    """``STAGES`` is listed in data-flow order: sorting it changes nothing."""
    assert names(topological(STAGES)) == names(STAGES)


@st.composite
def dags(draw):
    """A random acyclic graph: stage i may only need stages with a lower index, then shuffled."""
    n = draw(st.integers(1, 12))
    deps = [draw(st.sets(st.integers(0, i - 1), max_size=3)) if i else set() for i in range(n)]
    stages = [node(f"s{i}", *(f"s{j}" for j in sorted(d))) for i, d in enumerate(deps)]
    return draw(st.permutations(stages))


@settings(max_examples=200, deadline=None)
@given(dags())
def test_order_properties(stages):
    got = topological(list(stages))
    assert sorted(names(got)) == sorted(names(stages))  # each stage exactly once
    pos = {s.name: i for i, s in enumerate(got)}
    assert all(pos[d] < pos[s.name] for s in got for d in s.inputs)
    assert names(topological(got)) == names(got)  # an ordered list is left as it is
