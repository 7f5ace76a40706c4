"""What a test needs from the machine: a Debian program or an optional Python package.

Outside CI a missing one skips the test (a developer's machine may lack it); with CI set
(.ci/run installs every one of them) it fails the test, so a missing install step can never
turn into a silently skipped test."""

from __future__ import annotations

import importlib
import os
import shutil
from types import ModuleType

import pytest


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def require_binary(name: str, *candidates: str) -> str:
    """The path of a Debian-installed program; skipped only outside CI (CI=true: fail)."""
    for path in (name, *candidates):
        found = shutil.which(path)
        if found:
            return found
    if in_ci():
        pytest.fail(f"{name} is not installed but CI is set: .ci/run must apt-get install it")
    pytest.skip(f"{name} not installed (apt-get install it; in CI this test fails instead)")


def require_module(name: str) -> ModuleType:
    """An optional Python package (an extra of pyproject.toml); skipped only outside CI."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        if in_ci():
            pytest.fail(f"{name} cannot be imported but CI is set ({exc}): the Makefile "
                        "installs the extras", pytrace=False)
        pytest.skip(f"{name} not installed ({exc}); in CI this test fails instead")
