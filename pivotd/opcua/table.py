"""The node table: the PackML rows (pivotd.opcua.model), pivotd's own objects
(pivotd.opcua.objects) and one object per tool of the config's tool table; and the tables of
docs/opcua.md generated from it (tests/opcua/test_opcua_docs.py checks the page)."""

from __future__ import annotations

from dataclasses import dataclass, field

from pivotd.opcua.model import (
    ANALOG_ITEM_TYPE,
    BASE_ANALOG_TYPE,
    BASE_DATA_VARIABLE,
    BASE_OBJECT_TYPE,
    ENUMERATION,
    FINITE_STATE_MACHINE_TYPE,
    FINITE_STATE_VARIABLE_TYPE,
    FOLDER_TYPE,
    OBJECTS_FOLDER,
    PACKML,
    PACKML_ROWS,
    PIVOTD,
    PROPERTY_TYPE,
    STATE_TYPE,
    STRUCTURE,
    TRANSITION_TYPE,
    UNITS,
    Node,
)
from pivotd.opcua.objects import pivotd_rows, tool_rows


@dataclass(frozen=True)
class Model:
    """The node table for a tool table."""

    nodes: tuple[Node, ...] = field(default_factory=tuple)

    def by_id(self) -> dict[str, Node]:
        return {n.node_id: n for n in self.nodes}


#: The fixed rows (types, the cell's instance, pivotd's objects); the tools come from the
#: config (:func:`tool_rows`).
TABLE: tuple[Node, ...] = (*PACKML_ROWS, *pivotd_rows())


def model(tool_ids: tuple[int, ...] | list[int]) -> Model:
    rows = list(TABLE)
    for tool in sorted(tool_ids):
        rows.extend(tool_rows(tool))
    return Model(tuple(rows))


def _check_table() -> None:
    """NodeIds unique, every parent listed before its children (or a standard node)."""
    seen: set[str] = set()
    for row in TABLE:
        if row.node_id in seen:
            raise AssertionError(f"node {row.node_id} listed twice")
        if row.parent.startswith("ns=") and row.parent not in seen:
            raise AssertionError(f"node {row.node_id}: parent {row.parent} not listed before")
        seen.add(row.node_id)


_check_table()


_STANDARD_NAMES = {
    BASE_OBJECT_TYPE: "BaseObjectType", FOLDER_TYPE: "FolderType",
    BASE_DATA_VARIABLE: "BaseDataVariableType", PROPERTY_TYPE: "PropertyType",
    FINITE_STATE_VARIABLE_TYPE: "FiniteStateVariableType", STATE_TYPE: "StateType",
    TRANSITION_TYPE: "TransitionType", ANALOG_ITEM_TYPE: "AnalogItemType",
    BASE_ANALOG_TYPE: "BaseAnalogType", FINITE_STATE_MACHINE_TYPE: "FiniteStateMachineType",
    STRUCTURE: "Structure", ENUMERATION: "Enumeration", OBJECTS_FOLDER: "Objects",
    "i=1": "Boolean", "i=5": "UInt16", "i=6": "Int32", "i=7": "UInt32", "i=10": "Float",
    "i=11": "Double", "i=12": "String", "i=13": "DateTime", "i=17": "NodeId",
    "i=21": "LocalizedText", "i=884": "Range",
}


def _name_of(nid: str, rows: dict[str, Node]) -> str:
    if not nid:
        return ""
    if nid in _STANDARD_NAMES:
        return _STANDARD_NAMES[nid]
    row = rows.get(nid)
    return row.name if row is not None else nid


def markdown_types() -> str:
    """The PackML types of the table (docs/opcua.md): the specification's NodeIds."""
    rows = {r.node_id: r for r in TABLE}
    lines = ["| NodeId | BrowseName | class | parent | type / data type | rule | notes |",
             "|---|---|---|---|---|---|---|"]
    for r in TABLE:
        if not r.node_id.startswith(f"ns={PACKML};"):
            continue
        kind = " / ".join(x for x in (_name_of(r.type_definition, rows),
                                      _name_of(r.data_type, rows)) if x)
        notes = r.doc
        if r.value is not None and not isinstance(r.value, dict):
            notes = f"= {r.value}" + (f"; {notes}" if notes else "")
        for ref, target in r.links:
            notes += ("; " if notes else "") + f"{ref.rstrip('<')} {_name_of(target, rows)}"
        if r.inputs:
            notes += ("; " if notes else "") + "in: " + ", ".join(
                f"{n} {_name_of(t.removesuffix('[]'), rows)}{'[]' * t.endswith('[]')}"
                for n, t, _ in r.inputs)
        lines.append(f"| {r.node_id.split(';', 1)[1]} | {r.browse_name} | {r.node_class} | "
                     f"{_name_of(r.parent, rows)} | {kind} | {r.rule} | {notes} |")
    return "\n".join(lines)


def markdown_instance(tool_ids: tuple[int, ...] = (1,)) -> str:
    """The cell's instance and pivotd's objects (docs/opcua.md), tools as ``Tool1``."""
    rows = {r.node_id: r for r in model(tool_ids).nodes}
    lines = ["| NodeId (ns=3;s=...) | class | type / data type | unit | access | meaning |",
             "|---|---|---|---|---|---|"]
    for r in model(tool_ids).nodes:
        if not r.node_id.startswith(f"ns={PIVOTD};s="):
            continue
        kind = " / ".join(x for x in (_name_of(r.type_definition, rows),
                                      _name_of(r.data_type, rows)) if x)
        access = "operator" if r.writable or r.method else "read"
        meaning = r.doc
        if r.value is not None:
            meaning = f"= {r.value}" + (f"; {meaning}" if meaning else "")
        if r.inputs or r.outputs:
            args = ", ".join(f"{n} {_name_of(t.removesuffix('[]'), rows)}"
                             f"{'[]' * t.endswith('[]')}" for n, t, _ in r.inputs)
            outs = ", ".join(f"{n} {_name_of(t, rows)}" for n, t, _ in r.outputs)
            meaning += f" ({args})" + (f" -> {outs}" if outs else "")
        unit = UNITS[r.unit].code if r.unit else ""
        lines.append(f"| {r.node_id.split(';s=', 1)[1]} | {r.node_class} | {kind} | {unit} | "
                     f"{access} | {meaning} |")
    return "\n".join(lines)


def generated_blocks() -> dict[str, str]:
    """The generated blocks of docs/opcua.md by marker name."""
    return {"types": markdown_types(), "instance": markdown_instance()}


if __name__ == "__main__":
    for name, text in generated_blocks().items():
        print(f"<!-- generated: {name} -->\n{text}\n<!-- end -->\n")
