"""docs/error-codes.md is checked against pivotd/errors.py, the one table of error codes:
every class with its own code has its row (code and class name), every row names a class
with that code, and no two classes share a code."""

from __future__ import annotations

import re
from pathlib import Path

import pivotd.errors as errors

REPO = Path(__file__).resolve().parents[2]
ROW = re.compile(r"^\| (\d+) \| `(\w+)`")


def _classes_by_code() -> dict[int, list[str]]:
    found: dict[int, list[str]] = {}
    for name in dir(errors):
        cls = getattr(errors, name)
        if isinstance(cls, type) and issubclass(cls, errors.PivotdError) and (
                cls.__module__ == errors.__name__):
            # a class with its base's code is documented in its base's row
            if cls is errors.PivotdError or cls.code != cls.__mro__[1].code:
                found.setdefault(cls.code, []).append(name)
    return found


def _doc_rows() -> dict[int, str]:
    rows: dict[int, str] = {}
    for line in (REPO / "docs" / "error-codes.md").read_text().splitlines():
        match = ROW.match(line)
        if match:
            code = int(match.group(1))
            assert code not in rows, f"docs/error-codes.md lists {code} twice"
            rows[code] = match.group(2)
    return rows


def test_no_two_classes_share_a_code():
    shared = {code: names for code, names in _classes_by_code().items() if len(names) > 1}
    assert shared == {}


def test_every_code_is_documented_with_its_class():
    rows = _doc_rows()
    for code, (name,) in sorted(_classes_by_code().items()):
        assert rows.get(code) == name, (
            f"docs/error-codes.md: code {code} should be `{name}`, found {rows.get(code)!r}")


def test_every_documented_code_exists():
    codes = _classes_by_code()
    for code, name in sorted(_doc_rows().items()):
        assert code in codes and name in codes[code], (
            f"docs/error-codes.md lists {code} `{name}`, which pivotd/errors.py does not have")
