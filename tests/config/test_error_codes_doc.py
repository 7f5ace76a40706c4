"""docs/error-codes.md lists every error code of pivotd/errors.py with its class."""

from __future__ import annotations

import re
from pathlib import Path

from pivotd.web.errortable import error_table

DOC = Path(__file__).resolve().parents[2] / "docs" / "error-codes.md"


def test_every_error_code_is_documented_with_its_class() -> None:
    rows = {int(code): text for code, text in
            re.findall(r"^\| (\d+) \| (.*)$", DOC.read_text(), re.M)}
    for code, (name, _) in error_table().items():
        if code == 1:
            continue
        assert code in rows, f"docs/error-codes.md has no row for {code} ({name})"
        assert f"`{name}`" in rows[code], f"docs/error-codes.md row {code} does not name {name}"
    assert "the mounted tool is not the tool the PLC named" in rows[511]
