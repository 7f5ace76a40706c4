"""Where the shipped configuration lives.

The repository keeps the default config, the scenes and the example configs in ``config/`` at
its top; the wheel ships the same files as package data at ``pivotd/defaults/`` (pyproject.toml maps
the package ``pivotd.defaults`` to ``config/``). :func:`config_dir` finds them through
``importlib.resources`` in an installed copy and falls back to the checkout's ``config/`` when
pivotd runs from a source tree (an editable install or ``PYTHONPATH=.``), so both behave the
same and neither depends on the working directory.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from pivotd.errors import ConfigError

DEFAULT_CONFIG_NAME = "pivotd.yaml"


def config_dir() -> Path:
    """The directory holding ``pivotd.yaml``, ``scenes/`` and ``examples/`` (absolute)."""
    shipped = resources.files("pivotd") / "defaults"
    if shipped.is_dir() and (shipped / DEFAULT_CONFIG_NAME).is_file():
        return Path(str(shipped)).resolve()
    checkout = Path(__file__).resolve().parent.parent / "config"
    if (checkout / DEFAULT_CONFIG_NAME).is_file():
        return checkout
    raise ConfigError(
        f"the shipped configuration is missing: neither {shipped} (an installed wheel) nor "
        f"{checkout} (a source checkout) holds {DEFAULT_CONFIG_NAME}; reinstall pivotd or "
        "pass --config FILE")


def default_config_path() -> Path:
    """The shipped default daemon config (the whole simulated cell in process)."""
    return config_dir() / DEFAULT_CONFIG_NAME


def scenes_dir() -> Path:
    """The shipped simulated-cell scenes (docs/scene.md)."""
    return config_dir() / "scenes"


def default_scene_path() -> Path:
    """The shipped default scene."""
    return scenes_dir() / "default.yaml"


def examples_dir() -> Path:
    """The shipped example configs for real cells."""
    return config_dir() / "examples"


def shipped_scene_names() -> list[str]:
    """The names ``--scene`` accepts for the shipped scenes (``default``, ``fast``, ...)."""
    return sorted(p.stem for p in scenes_dir().glob("*.yaml"))


def resolve_scene(arg: str | None, option: str = "--scene") -> Path:
    """The scene file a ``--scene`` argument means: None is the shipped default scene, an
    existing file is itself, a bare name (``fast`` or ``fast.yaml``) is that shipped scene, so
    the same command works from a checkout and from an installed wheel (whose scenes live in
    the package, not in the working directory). Absolute path; CliError when it is none."""
    from pivotd.errors import CliError

    if arg is None:
        return default_scene_path()
    path = Path(arg).expanduser()
    if path.is_file():
        return path.resolve()
    name = path.name[:-5] if path.name.endswith(".yaml") else path.name
    shipped = scenes_dir() / f"{name}.yaml"
    # a bare name, or a checkout path (config/scenes/x.yaml) run from another directory
    if shipped.is_file() and (path.parent == Path(".") or path.parent.name == "scenes"):
        return shipped
    raise CliError(f"{option} {arg}: no such file, and not a shipped scene (shipped: "
                   f"{', '.join(shipped_scene_names())}, in {scenes_dir()})")


def monitoring_dir() -> Path:
    """The shipped fleet monitoring files: ``prometheus-alerts.yaml`` (alerting rules),
    ``grafana-dashboard.json`` and ``grafana-provisioning.yaml`` (docs/fleet.md)."""
    return config_dir() / "monitoring"
