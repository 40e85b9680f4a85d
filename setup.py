"""Build script shared by the two install paths of ehs_ros.

pip (PEP 517: ``pip install .`` / ``pip install -e .``, the dev and CI path)
    All metadata, dependencies and the ``ehs-*`` console scripts come from pyproject.toml.
    This file only adds the data files: the ament index marker, package.xml, msgs_config/,
    the launch file, and the ``lib/ehs_ros/{plant,controller,recorder,replay}`` launchers (small sh
    files from scripts/ros2_exec/ that run the environment's own interpreter), so that
    ``ros2 run ehs_ros <node>`` finds them once AMENT_PREFIX_PATH names the environment.

colcon (build type ament_python on an apt ROS 2 install, see package.xml)
    colcon runs ``python3 setup.py ...`` itself, for --symlink-install from its build
    directory where pyproject.toml is absent, so here this file also gives name, version,
    packages and console scripts (read from pyproject.toml beside the real setup.py). The
    node scripts ``plant``, ``controller``, ``recorder`` and ``replay`` are added as console scripts in
    this mode only, and setup.cfg ([develop] script_dir, [install] install_scripts) sends
    every console script to lib/ehs_ros, where ``ros2 run`` looks. pip ignores those two
    setup.cfg options (a wheel sets its own script directory), so they cannot redirect
    pip's ``bin/ehs-*`` scripts; tests/test_packaging.py checks both modes.

Which mode: any PEP 517 front end imports ``setuptools.build_meta`` before running this
file; ``python3 setup.py`` run directly (what colcon does) does not. EHS_ROS_SETUP_MODE=pip
or =colcon overrides the guess.
"""

from __future__ import annotations

import os
import sys
from glob import glob

PACKAGE = "ehs_ros"
NODES = ("plant", "controller", "recorder", "replay")
HERE = os.path.dirname(os.path.realpath(__file__))


def node_console_scripts() -> list[str]:
    """The colcon-only console scripts: ``lib/ehs_ros/<node>`` -> ehs_ros.nodes.<node>:main."""
    return [f"{node} = {PACKAGE}.nodes.{node}:main" for node in NODES]


def setup_mode() -> str:
    forced = os.environ.get("EHS_ROS_SETUP_MODE", "").strip().lower()
    if forced:
        if forced not in ("pip", "colcon"):
            raise SystemExit(f"EHS_ROS_SETUP_MODE must be 'pip' or 'colcon', not {forced!r}")
        return forced
    return "pip" if "setuptools.build_meta" in sys.modules else "colcon"


def _files(pattern: str) -> list[str]:
    # Relative to this directory (colcon refuses absolute data_files), sorted for stable builds.
    return sorted(glob(pattern, root_dir=HERE))


def data_files(mode: str) -> list[tuple[str, list[str]]]:
    """(install directory relative to the prefix, [source files]) pairs."""
    files = [
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/msgs_config", _files("msgs_config/*.yaml")),
        (f"share/{PACKAGE}/launch", _files("launch/*.launch.py")),
    ]
    if mode == "pip":
        files.append((f"lib/{PACKAGE}", [f"scripts/ros2_exec/{node}" for node in NODES]))
    return [(dest, sources) for dest, sources in files if sources]


def pyproject() -> dict:
    import tomllib  # Python >= 3.11, which pyproject.toml requires anyway

    with open(os.path.join(HERE, "pyproject.toml"), "rb") as stream:
        return tomllib.load(stream)


def colcon_console_scripts() -> list[str]:
    scripts = pyproject()["project"].get("scripts", {})
    return [f"{name} = {target}" for name, target in scripts.items()] + node_console_scripts()


def _merge_console_scripts(entry_points, extra: list[str]) -> dict:
    """Add ``extra`` ("name = module:func") to console_scripts in any form setuptools keeps."""
    entry_points = dict(entry_points or {})
    current = entry_points.get("console_scripts") or []
    if isinstance(current, str):
        current = [line for line in current.splitlines() if line.strip()]
    elif isinstance(current, dict):
        current = [f"{name} = {target}" for name, target in current.items()]
    names = {line.split("=", 1)[0].strip() for line in current}
    entry_points["console_scripts"] = list(current) + [
        line for line in extra if line.split("=", 1)[0].strip() not in names
    ]
    return entry_points


def _license_text(license_field) -> str | None:
    return license_field.get("text") if isinstance(license_field, dict) else license_field


def main() -> None:
    from setuptools import find_packages, setup
    from setuptools.dist import Distribution

    mode = setup_mode()
    if mode == "pip":

        class PipDistribution(Distribution):
            def has_data(self):
                # setuptools' editable_wheel installs data files only if the distribution has
                # `has_data`, which it lacks (it has has_data_files), so `pip install -e .`
                # would skip share/ and lib/ehs_ros (pypa/setuptools#3399). Regular wheels
                # are unaffected.
                return self.has_data_files()

        setup(distclass=PipDistribution, data_files=data_files(mode))
        return

    class ColconDistribution(Distribution):
        """Keeps the node console scripts when a pyproject.toml in the working directory
        is applied after setup()'s arguments (setuptools would replace them)."""

        def parse_config_files(self, *args, **kwargs):
            super().parse_config_files(*args, **kwargs)
            self.entry_points = _merge_console_scripts(self.entry_points, colcon_console_scripts())

    project = pyproject()["project"]
    setup(
        distclass=ColconDistribution,
        name=project["name"],
        version=project["version"],
        description=project.get("description", ""),
        license=_license_text(project.get("license")),
        python_requires=project.get("requires-python"),
        packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
        data_files=data_files(mode),
        entry_points={"console_scripts": colcon_console_scripts()},
        zip_safe=False,
    )


if __name__ == "__main__":
    main()
