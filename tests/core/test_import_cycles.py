"""pivotd's packages read top-down: no two modules import each other, directly or through
others, even inside a function (tests/core/import_graph.py builds the graph from the source).
A cycle is a sign that one module holds two roles: split it (docs/development.md)."""

from __future__ import annotations

from import_graph import cycles, import_graph, module_files


def test_the_graph_is_read_from_every_module():
    files = module_files()
    assert "pivotd.drivers.sim.world" in files and "pivotd.procedure.jobs.pivot" in files
    graph = import_graph()
    # imports inside functions are edges too: the registry imports its drivers lazily
    assert "pivotd.procedure.jobs" in graph["pivotd.web.hub"]
    assert "pivotd.drivers.sim.render_worker" in graph["pivotd.drivers.sim.world"]


def test_the_cycle_finder_finds_a_cycle_through_a_function_level_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    found = cycles(import_graph())
    assert found == [], "import cycles: " + "; ".join(" <-> ".join(c) for c in found)
