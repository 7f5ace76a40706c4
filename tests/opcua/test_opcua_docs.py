"""docs/opcua.md against the node table: the generated blocks are the table's, and the
NodeIds the prose names exist."""

from __future__ import annotations

import re
from pathlib import Path

from pivotd.opcua import table

DOC = Path(__file__).resolve().parents[2] / "docs" / "opcua.md"


def _block(text: str, name: str) -> str:
    match = re.search(rf"<!-- generated: {name} -->\n(.*?)\n<!-- end -->", text, re.S)
    assert match, f"docs/opcua.md has no generated block {name!r}"
    return match.group(1)


def test_generated_blocks_are_the_node_table() -> None:
    text = DOC.read_text()
    for name, expected in table.generated_blocks().items():
        assert _block(text, name) == expected, (
            f"docs/opcua.md block {name} differs from pivotd/opcua: paste the output of "
            "`python -m pivotd.opcua.table`")


def test_paths_named_in_the_prose_exist() -> None:
    text = DOC.read_text().split("## Node tree")[0]
    ids = {n.node_id for n in table.model((1,)).nodes}
    named = set(re.findall(r"ns=3;s=([A-Za-z0-9.]+)", text))
    assert named, "the prose names no node"
    for path in named:
        path = path.rstrip(".")
        assert f"ns=3;s={path}" in ids, path
    for path in re.findall(r"`(Pivotd\.[A-Za-z0-9.]+)`", text):
        assert f"ns=3;s={path}" in ids, path
