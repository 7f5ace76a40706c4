"""The package list in pyproject.toml covers every package directory of the checkout.

pyproject.toml names the packages one by one because two of them live outside ``pivotd/``
(``drivers/`` installs as ``pivotd.drivers``, ``config/`` as ``pivotd.defaults``): a new
sub-package that is not listed would be missing from the wheel, and only an installed wheel
would show it.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def _packages_on_disk(root: Path, name: str) -> set[str]:
    found = set()
    for init in root.rglob("__init__.py"):
        if "__pycache__" in init.parts:
            continue
        rel = init.parent.relative_to(root)
        found.add(".".join([name, *rel.parts]))
    return found


def test_every_package_directory_is_listed():
    setuptools = _pyproject()["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    mapped = setuptools["package-dir"]
    assert mapped == {"pivotd.drivers": "drivers", "pivotd.defaults": "config"}
    on_disk = _packages_on_disk(REPO / "pivotd", "pivotd") | _packages_on_disk(
        REPO / "drivers", "pivotd.drivers") | {"pivotd.defaults"}
    assert listed == on_disk, (
        f"missing from pyproject.toml: {sorted(on_disk - listed)}; "
        f"listed but not on disk: {sorted(listed - on_disk)}")


def test_drivers_import_from_the_top_level_folder():
    import pivotd.drivers.sim.world as world

    assert Path(world.__file__).resolve().parent == REPO / "drivers" / "sim"
    assert not (REPO / "pivotd" / "drivers").exists()


def test_top_level_reads_as_the_design_names_it():
    for name in ("pyproject.toml", "pivotd", "drivers", "config", "systemd", "tests",
                 "README.md"):
        assert (REPO / name).exists(), name
    assert not (REPO / "setup.py").exists()
