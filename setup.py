"""Package layout that pyproject.toml cannot express alone.

The repository keeps the shipped configuration (default config, scenes, example configs) in
``config/`` at its top, where integrators look for it; the wheel must carry the same files as
package data inside the pivotd namespace. setuptools maps the data package ``pivotd.defaults``
to ``config/`` here (``pivotd/resources.py`` finds it at run time). Everything else is in
pyproject.toml.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["pivotd", "pivotd.*"]), "pivotd.defaults"],
    package_dir={"pivotd.defaults": "config"},
    package_data={
        "pivotd": ["py.typed", "web/static/*"],
        "pivotd.defaults": ["*.yaml", "scenes/*.yaml", "examples/*.yaml"],
    },
    include_package_data=False,
)
