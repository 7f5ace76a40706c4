"""What may import what: every import goes down the layers of docs/development.md (or stays
in its layer), function-level imports included (tests/core/import_graph.py).

The table below is the one source; the development guide's layering table is checked
against it, so the two cannot drift apart.
"""

from __future__ import annotations

from pathlib import Path

from import_graph import import_graph, module_files

REPO = Path(__file__).resolve().parents[2]

#: bottom to top: (layer, module prefixes); a module belongs to its longest matching prefix
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundation", ("pivotd", "pivotd.errors", "pivotd.joints", "pivotd.threads",
                    "pivotd.configtools", "pivotd.resources", "pivotd.protocols",
                    "pivotd.registry", "pivotd.processes")),
    ("pure core", ("pivotd.kinematics", "pivotd.vision", "pivotd.calibration")),
    ("device drivers", ("pivotd.drivers", "pivotd.drivers.camera", "pivotd.drivers.robot")),
    ("simulated cell", ("pivotd.drivers.sim",)),
    ("procedure", ("pivotd.procedure",)),
    ("PLC interface", ("pivotd.plc",)),
    ("configuration and devices", ("pivotd.config", "pivotd.preflight", "pivotd.devices",
                                   "pivotd.opcua.config")),
    ("daemon core", ("pivotd.daemon",)),
    ("status page, metrics, MQTT", ("pivotd.web",)),
    ("OPC UA server", ("pivotd.opcua",)),
    ("service", ("pivotd.daemon.service",)),
    ("command line", ("pivotd.commands", "pivotd.cli", "pivotd.__main__")),
)


def layer_of(module: str) -> int:
    best, rank = "", -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            # "pivotd" is the package's own __init__ only: a new sub-package needs its row
            inside = module.startswith(prefix + ".") and prefix != "pivotd"
            if (module == prefix or inside) and len(prefix) > len(best):
                best, rank = prefix, index
    assert rank >= 0, f"{module} is in no layer of tests/core/test_layers.py"
    return rank


def test_every_module_has_a_layer():
    for module in module_files():
        layer_of(module)


def test_imports_go_down_the_layers():
    upward = [
        f"{a} ({LAYERS[layer_of(a)][0]}) imports {b} ({LAYERS[layer_of(b)][0]})"
        for a, targets in sorted(import_graph().items()) for b in sorted(targets)
        if layer_of(b) > layer_of(a)]
    assert upward == [], "imports up the layers:\n" + "\n".join(upward)


def test_the_layer_rule_can_fail():
    assert layer_of("pivotd.daemon.service") > layer_of("pivotd.web.hub") > layer_of(
        "pivotd.daemon.core") > layer_of("pivotd.procedure.jobs.pivot")
    assert layer_of("pivotd.drivers.sim.world") > layer_of("pivotd.drivers.robot.modbus")


def test_the_development_guide_lists_the_layers():
    guide = (REPO / "docs" / "development.md").read_text()
    for index, (name, prefixes) in enumerate(LAYERS):
        names = ", ".join(f"`{p}`" for p in prefixes)
        assert f"| {index} | {name} | {names} |" in guide, (
            f"docs/development.md's layering table lacks the row of layer {index} ({name})")
