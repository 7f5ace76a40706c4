"""Error code -> class name and meaning, derived from pivotd.errors (the one table in code)."""

from __future__ import annotations

import re
from functools import lru_cache

from pivotd import errors


def _walk(cls: type) -> list[type]:
    out = [cls]
    for sub in cls.__subclasses__():
        out.extend(_walk(sub))
    return out


#: a parenthesis naming source files, "(pivotd/procedure/motion_check.py)": for developers
_SOURCE_REFERENCE = re.compile(r"\s*\([^()]*\.py\)")


def one_line(doc: str) -> str:
    """A docstring's first sentence on one line: whitespace collapsed, no source paths."""
    text = " ".join(doc.split())
    first = re.split(r"(?<=\.)\s", text, maxsplit=1)[0]
    return _SOURCE_REFERENCE.sub("", first).replace("``", "")


@lru_cache(maxsize=1)
def error_table() -> dict[int, tuple[str, str]]:
    """{code: (class name, meaning)} for every class of pivotd.errors; the meaning is the
    first sentence of the class docstring (else the class name in words)."""
    table: dict[int, tuple[str, str]] = {}
    for cls in _walk(errors.PivotdError):
        if cls.__module__ != errors.__name__:
            continue
        code = int(cls.__dict__.get("code", 0) or 0)
        if not code or code in table and cls.__dict__.get("code") is None:
            continue
        doc = (cls.__doc__ or "").strip()
        if doc and cls is not errors.PivotdError:
            meaning = one_line(doc)
        else:
            meaning = re.sub(r"(?<!^)([A-Z])", r" \1", cls.__name__).lower()
        table.setdefault(code, (cls.__name__, meaning))
    table[1] = ("PivotdError", "internal error: a job or the daemon raised an unexpected "
                "exception (the log has the traceback)")
    return table


def error_info(code: int) -> dict[str, str]:
    """{"name": class name, "meaning": one line} for ``code`` (an unknown code says so)."""
    name, meaning = error_table().get(int(code), ("", f"unknown error code {int(code)}"))
    return {"name": name, "meaning": meaning}
