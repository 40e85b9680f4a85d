"""Packaging: what `pip install` (regular or -e) puts into the environment's prefix for ROS 2.

The ament index marker, share/ehs_ros/{package.xml,msgs_config,launch} and the
lib/ehs_ros/{plant,controller,recorder,replay} launchers must be where `ros2 run` and
ament_index_python look once AMENT_PREFIX_PATH names the environment (sys.prefix), and the
pip metadata, package.xml and the colcon console scripts must agree. See setup.py.
"""

from __future__ import annotations

import importlib.util
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import xml.etree.ElementTree as ET
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PREFIX = Path(sys.prefix)
PACKAGE = "ehs_ros"
NODES = ("plant", "controller", "recorder", "replay")
LOOP_NODES = ("plant", "controller", "recorder")
REINSTALL = "reinstall with `bash scripts/test` (it reinstalls when packaging inputs change) or `pip install -e .`"


@pytest.fixture
def ament_prefix(monkeypatch) -> Path:
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(PREFIX))
    return PREFIX


def _pyproject() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as stream:
        return tomllib.load(stream)


def _setup_module():
    """setup.py as a module (its setup() call is guarded by __name__ == '__main__')."""
    spec = importlib.util.spec_from_file_location("ehs_ros_setup_py", ROOT / "setup.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _share() -> Path:
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(PACKAGE))


# -- ament index and share/ ------------------------------------------------------------------


def test_package_prefix_resolves_to_environment(ament_prefix):
    from ament_index_python.packages import get_package_prefix

    marker = ament_prefix / "share/ament_index/resource_index/packages" / PACKAGE
    assert marker.is_file(), f"no ament index marker {marker}: {REINSTALL}"
    assert Path(get_package_prefix(PACKAGE)).resolve() == ament_prefix.resolve()


def test_share_directory_holds_manifest_config_and_launch(ament_prefix):
    share = _share()
    assert share.resolve() == (ament_prefix / "share" / PACKAGE).resolve()
    manifest = share / "package.xml"
    assert manifest.is_file()
    assert ET.parse(manifest).getroot().findtext("name") == PACKAGE

    installed = {p.name for p in (share / "msgs_config").glob("*.yaml")}
    in_repo = {p.name for p in (ROOT / "msgs_config").glob("*.yaml")}
    assert "topics.yaml" in installed
    assert in_repo <= installed, f"msgs_config files not installed: {sorted(in_repo - installed)}; {REINSTALL}"

    launch_file = share / "launch" / "ehs_loop.launch.py"
    assert launch_file.is_file(), f"{launch_file} missing; {REINSTALL}"


def test_node_launchers_are_installed_and_executable(ament_prefix):
    from ament_index_python.packages import get_package_prefix

    lib = Path(get_package_prefix(PACKAGE)) / "lib" / PACKAGE
    assert sorted(p.name for p in lib.iterdir()) == sorted(NODES)
    for node in NODES:
        launcher = lib / node
        assert launcher.is_file()
        # ros2 run lists only files it may execute (os.access X_OK), for anyone who runs it.
        assert os.access(launcher, os.X_OK), f"{launcher} is not executable"
        assert launcher.stat().st_mode & 0o111 == 0o111, oct(launcher.stat().st_mode)
        source = ROOT / "scripts" / "ros2_exec" / node
        assert launcher.read_bytes() == source.read_bytes(), f"{launcher} is stale; {REINSTALL}"


# -- metadata agreement ------------------------------------------------------------------------


def test_launchers_match_console_scripts():
    scripts = _pyproject()["project"]["scripts"]
    for node in NODES:
        assert scripts.get(f"ehs-{node}") == f"{PACKAGE}.nodes.{node}:main"
        text = (ROOT / "scripts" / "ros2_exec" / node).read_text()
        assert f"-m {PACKAGE}.nodes.{node} " in text
        assert f'"$prefix/bin/ehs-{node}"' in text
        assert text.count("ehs_ros.nodes.") == text.count(f"ehs_ros.nodes.{node}")
    setup_py = _setup_module()
    assert tuple(setup_py.NODES) == NODES
    assert setup_py.node_console_scripts() == [f"{n} = {PACKAGE}.nodes.{n}:main" for n in NODES]
    colcon = setup_py.colcon_console_scripts()
    for name, target in scripts.items():
        assert f"{name} = {target}" in colcon


def _installed_distribution() -> metadata.Distribution:
    """ehs_ros as installed in this environment (not a stray ehs_ros.egg-info in the work tree)."""
    site = [Path(p).resolve() for p in sys.path if p and Path(p).resolve().is_relative_to(PREFIX.resolve())]
    for dist in metadata.distributions(name=PACKAGE):
        if Path(dist.locate_file("")).resolve() in site:
            return dist
    pytest.fail(f"{PACKAGE} is not installed in {PREFIX}; {REINSTALL}")


def test_installed_entry_points_are_exactly_the_pyproject_scripts():
    dist = _installed_distribution()
    installed = {ep.name: ep.value for ep in dist.entry_points if ep.group == "console_scripts"}
    assert installed == _pyproject()["project"]["scripts"]
    for name in installed:
        assert (PREFIX / "bin" / name).is_file(), f"{PREFIX / 'bin' / name} missing"
    # The bare node names belong in lib/ehs_ros only, never in bin/.
    recorded = {Path(f).name for f in dist.files or [] if Path(f).parent.name == "bin"}
    assert not recorded & set(NODES)


def test_package_xml_matches_pyproject():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == PACKAGE
    assert root.findtext("version") == _pyproject()["project"]["version"]
    assert root.findtext("export/build_type") == "ament_python"
    exec_depends = {e.text for e in root.findall("exec_depend")}
    for dep in ("rclpy", "sensor_msgs", "std_msgs", "rosgraph_msgs", "python3-numpy", "python3-yaml"):
        assert dep in exec_depends, dep


def test_shell_scripts_parse():
    for launcher in (ROOT / "scripts" / "ros2_exec").iterdir():
        subprocess.run(["sh", "-n", str(launcher)], check=True)
    for script in ("scripts/setup", "scripts/test", "scripts/lint", "scripts/run", ".ci/run", "docker/entrypoint.sh"):
        script = ROOT / script
        subprocess.run(["bash", "-n", str(script)], check=True)
    launch_text = (ROOT / "launch" / "ehs_loop.launch.py").read_text()
    compile(launch_text, "ehs_loop.launch.py", "exec")  # launch/launch_ros are apt-only: no import
    assert 'DeclareLaunchArgument(\n                "law"' in launch_text
    for node in LOOP_NODES:  # the loop's launch file; replay is started on its own
        assert f'node("{node}"' in launch_text


# -- the two setup.py modes --------------------------------------------------------------------


def test_pip_wheel_keeps_scripts_in_bin_and_data_in_prefix(tmp_path):
    """A wheel from this tree: ehs-* as entry points (pip writes them to bin/), no scripts
    redirected by setup.cfg, the launchers executable under .data/data/lib/ehs_ros."""
    tree = tmp_path / "tree"  # a copy, so the in-tree build leaves no build/ or egg-info here
    shutil.copytree(
        ROOT,
        tree,
        ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "out", "bags",
                                      "tests", "bench"),
    )
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(tree)],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-4000:]
    (wheel,) = (tmp_path / "dist").glob("*.whl")
    with zipfile.ZipFile(wheel) as archive:
        infos = {info.filename: info for info in archive.infolist()}
        data_dir = next(name.split("/")[0] for name in infos if ".data/" in name)
        assert not [n for n in infos if n.startswith(f"{data_dir}/scripts/")]
        entry_points = next(n for n in infos if n.endswith(".dist-info/entry_points.txt"))
        text = archive.read(entry_points).decode()
    import configparser

    groups = configparser.ConfigParser()
    groups.read_string(text)
    assert set(groups["console_scripts"]) == set(_pyproject()["project"]["scripts"])
    for node in NODES:
        info = infos[f"{data_dir}/data/lib/{PACKAGE}/{node}"]
        assert (info.external_attr >> 16) & 0o111, f"{node} lost its executable bits in the wheel"
    for path in (
        f"share/ament_index/resource_index/packages/{PACKAGE}",
        f"share/{PACKAGE}/package.xml",
        f"share/{PACKAGE}/msgs_config/topics.yaml",
        f"share/{PACKAGE}/launch/ehs_loop.launch.py",
    ):
        assert f"{data_dir}/data/{path}" in infos, path


def test_colcon_mode_setup_data():
    """What colcon-python-setup-py reads from `setup.py` (a --dry-run to 'config')."""
    pytest.importorskip("setuptools", reason="colcon's view of setup.py needs setuptools")
    code = (
        "import setuptools, json; from distutils.core import run_setup;"
        "d = run_setup('setup.py', script_args=('--dry-run',), stop_after='config');"
        "print(json.dumps({'data_files': d.data_files, 'entry_points': d.entry_points,"
        " 'name': d.get_name(), 'version': d.get_version()}, default=str))"
    )
    env = dict(os.environ, EHS_ROS_SETUP_MODE="colcon")
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, check=True, capture_output=True, text=True
    ).stdout
    import json

    data = json.loads(out.strip().splitlines()[-1])
    assert data["name"] == PACKAGE and data["version"] == _pyproject()["project"]["version"]
    destinations = {dest: sources for dest, sources in data["data_files"]}
    assert destinations["share/ament_index/resource_index/packages"] == [f"resource/{PACKAGE}"]
    assert destinations[f"share/{PACKAGE}"] == ["package.xml"]
    assert f"lib/{PACKAGE}" not in destinations  # colcon installs console scripts there instead
    console = data["entry_points"]["console_scripts"]
    console = console if isinstance(console, list) else [f"{k} = {v}" for k, v in console.items()]
    names = {line.split("=")[0].strip() for line in console}
    assert names == set(_pyproject()["project"]["scripts"]) | set(NODES)


# -- the controller starts through its launcher ------------------------------------------------


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_controller_launcher_runs_and_stops_on_sigint(ament_prefix, tmp_path, monkeypatch):
    if not (ROOT / PACKAGE / "nodes" / "controller.py").is_file():
        pytest.skip("ehs_ros/nodes/controller.py does not exist yet (the controller node is written separately)")
    import rclpy

    domain_id = random.randint(1, 100)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("ROS_LOG_DIR", str(tmp_path / "ros_log"))
    launcher = ament_prefix / "lib" / PACKAGE / "controller"
    log = tmp_path / "controller.log"

    def _default_sigint():  # a child of a shell that ignores SIGINT would inherit SIG_IGN
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    started = time.monotonic()
    with open(log, "wb") as output:  # started before rclpy spawns threads here (preexec_fn)
        proc = subprocess.Popen(
            [str(launcher), "--ros-args", "-p", "law:=optimal_reaching"],
            stdin=subprocess.DEVNULL,
            stdout=output,
            stderr=subprocess.STDOUT,
            preexec_fn=_default_sigint,
        )
    # A probe in the same domain sees the controller join the ROS graph.
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    probe = rclpy.create_node("ehs_packaging_probe", context=context)
    try:
        joined = False
        while time.monotonic() - started < 60 and proc.poll() is None:
            names = {name for name, _ in probe.get_node_names_and_namespaces()}
            joined = joined or bool(names - {"ehs_packaging_probe"})
            if joined and time.monotonic() - started >= 2.5:
                break
            time.sleep(0.1)
        assert proc.poll() is None, f"controller exited with {proc.returncode}:\n{log.read_text()[-3000:]}"
        assert joined, f"controller did not join ROS domain {domain_id} in 60 s:\n{log.read_text()[-3000:]}"
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pytest.fail(f"controller ignored SIGINT for 20 s:\n{log.read_text()[-3000:]}")
        assert code == 0, f"controller exited with {code} on SIGINT:\n{log.read_text()[-3000:]}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        probe.destroy_node()
        rclpy.shutdown(context=context)


def test_dockerfile_takes_its_pip_bounds_from_pyproject(tmp_path):
    """docker/Dockerfile pip-installs what apt lacks with pyproject.toml's version bounds: run
    its selection script on the real pyproject.toml; nothing is versioned by hand there."""
    import re
    import subprocess
    import sys
    import tomllib

    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    script = re.search(r"<<'PY' > /tmp/pip-deps.txt\n(.*?)\nPY\n", dockerfile, re.S).group(1)
    script = script.replace("/tmp/ehs_pyproject.toml", str(ROOT / "pyproject.toml"))
    chosen = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True,
                            text=True).stdout.split("\n")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert [d for d in chosen if d] == [d for d in deps if not d.startswith("ros-")
                                        and not re.match(r"(numpy|pyyaml|tqdm|scipy)\b", d)]
    assert any(d.startswith("numba") for d in chosen) and any(d.startswith("mcap") for d in chosen)
    assert not re.search(r'"(numba|mcap)[<>=]', dockerfile), "version bounds belong in pyproject.toml"
    assert (ROOT / ".dockerignore").is_file()


def test_the_two_dockerignore_files_agree():
    """BuildKit reads docker/Dockerfile.dockerignore, the legacy builder the root .dockerignore:
    the build context must not depend on the builder."""
    def rules(path):
        return [line for line in path.read_text().splitlines() if line and not line.startswith("#")]

    assert rules(ROOT / ".dockerignore") == rules(ROOT / "docker" / "Dockerfile.dockerignore")


def _dockerfile_apt_packages() -> list[str]:
    """The packages of docker/Dockerfile's apt-get install."""
    import re

    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    command = re.search(r"apt-get install -y --no-install-recommends(.*?)&&", dockerfile, re.S).group(1)
    return command.replace("\\", " ").split()


def test_the_dockerfile_installs_every_exec_depend_of_package_xml():
    """docker/Dockerfile's apt list is package.xml's exec_depends (ROS keys as ros-jazzy-<key>,
    python3-* keys as they are; a -pip key comes from pip with pyproject.toml's bounds), plus
    the build tools and nothing else; its `apt` set of the pip selection is the Python ones."""
    import ast
    import re

    root = ET.fromstring((ROOT / "package.xml").read_text(encoding="utf-8"))
    keys = [e.text for e in root.findall("exec_depend")]
    wanted = {f"ros-jazzy-{key.replace('_', '-')}" if not key.startswith("python3-") else key
              for key in keys if not key.endswith("-pip")}
    apt = _dockerfile_apt_packages()
    tools = {"python3-pip", "python3-colcon-common-extensions"}
    assert len(apt) == len(set(apt)), apt
    assert sorted(wanted - set(apt)) == [], "package.xml exec_depends the Dockerfile does not apt-install"
    assert sorted(set(apt) - wanted - tools) == [], "apt packages of the Dockerfile that package.xml lacks"
    by_key = {key: dist for dist, key in THIRD_PARTY.values() if key is not None and dist is not None}
    python_apt = {by_key[p] for p in apt if p.startswith("python3-") and p not in tools}
    script = (ROOT / "docker" / "Dockerfile").read_text()
    apt_set = re.search(r"^apt = (\{.*\})$", script, re.M).group(1)
    assert ast.literal_eval(apt_set) == python_apt
    for key in keys:                      # a -pip key is pip-installed: pyproject.toml requires it
        if key.endswith("-pip"):
            dist = by_key[key]
            assert any(_requirement_name(d) == _normalized(dist) for d in _pyproject()["project"]["dependencies"])


# -- declared dependencies ---------------------------------------------------------------------

#: Each third-party top-level module that ehs_ros/, tests/, bench/ or launch/ imports: the
#: pyproject.toml requirement that installs it, and its package.xml rosdep key (None: no usable
#: key, so package.xml must name the requirement in its pip-only comment). A module missing here
#: fails the test below: declare it in both files, then add it.
THIRD_PARTY: dict[str, tuple[str | None, str | None]] = {
    "numpy": ("numpy", "python3-numpy"),
    "yaml": ("pyyaml", "python3-yaml"),
    "matplotlib": ("matplotlib", None),      # python3-matplotlib of Ubuntu 24.04 is 3.6.3 (< 3.8)
    "PIL": ("pillow", None),                 # with matplotlib, from pip (matplotlib's pip wheel needs it)
    "tqdm": ("tqdm", "python3-tqdm"),
    "scipy": ("scipy", "python3-scipy"),
    "rosbags": ("rosbags", "python3-rosbags-pip"),
    "numba": ("numba", None),
    "mcap": ("mcap", None),
    "pymodbus": ("pymodbus", None),
    "dask": ("dask", None),
    "pyarrow": ("pyarrow", None),
    "apsw": ("apsw", None),
    "backports": ("backports.zstd", None),
    "rclpy": ("ros-jazzy-rclpy", "rclpy"),
    "builtin_interfaces": ("ros-jazzy-builtin-interfaces", "builtin_interfaces"),
    "diagnostic_msgs": ("ros-jazzy-diagnostic-msgs", "diagnostic_msgs"),
    "lifecycle_msgs": ("ros-jazzy-lifecycle-msgs", "lifecycle_msgs"),
    "rcl_interfaces": ("ros-jazzy-rcl-interfaces", "rcl_interfaces"),
    "rosgraph_msgs": ("ros-jazzy-rosgraph-msgs", "rosgraph_msgs"),
    "sensor_msgs": ("ros-jazzy-sensor-msgs", "sensor_msgs"),
    "std_msgs": ("ros-jazzy-std-msgs", "std_msgs"),
    "std_srvs": ("ros-jazzy-std-srvs", "std_srvs"),
    "ament_index_python": ("ros-jazzy-ament-index-python", "ament_index_python"),
    "launch": (None, "launch"),          # the launch file only: apt/colcon path, not on PyPI
    "launch_ros": (None, "launch_ros"),
    # tests and benchmarks
    "pytest": ("pytest", "python3-pytest"),
    "hypothesis": ("hypothesis", "python3-hypothesis"),
    "control": ("control", None),
}
#: Standard modules of a later Python than this one, imported behind a version check.
LATER_STDLIB = {"compression"}   # 3.14: compression.zstd (backports.zstd before)


def _normalized(name: str) -> str:
    import re

    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(requirement: str) -> str:
    import re

    return _normalized(re.split(r"[<>=!~;\[ ]", requirement.strip(), maxsplit=1)[0])


def _imported_top_level_modules(folder: str) -> dict[str, str]:
    """module -> one file importing it, for every absolute import under ROOT/folder."""
    import ast

    local = {p.stem for p in (ROOT / folder).glob("*.py")}  # tests/_bags.py, conftest, ...
    found: dict[str, str] = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if (top in sys.stdlib_module_names or top in LATER_STDLIB or top == PACKAGE
                        or top in local):
                    continue
                found.setdefault(top, str(path.relative_to(ROOT)))
    return found


def test_every_imported_third_party_module_is_declared():
    """pyproject.toml (the runtime dependencies for ehs_ros/, plus the test extra for tests/
    and the bench extra for bench/) and package.xml (exec/test depends, or its pip-only
    comment; not for bench/, which is no part of the ROS package) declare every third-party
    module the code imports."""
    import re

    project = _pyproject()["project"]
    runtime = {_requirement_name(r) for r in project["dependencies"]}
    extras = {name: {_requirement_name(r) for r in reqs}
              for name, reqs in project["optional-dependencies"].items()}
    scopes = {"ehs_ros": runtime, "tests": runtime | extras["test"], "bench": runtime | extras["bench"],
              "launch": None}
    text = (ROOT / "package.xml").read_text(encoding="utf-8")
    root = ET.fromstring(text)
    keys = {e.text for e in root.findall("exec_depend")}
    test_keys = keys | {e.text for e in root.findall("test_depend")}
    comments = " ".join(text.split("<!--")[i].split("-->")[0] for i in range(1, text.count("<!--") + 1))
    problems = []
    for folder, declared in scopes.items():
        for module, where in sorted(_imported_top_level_modules(folder).items()):
            if module not in THIRD_PARTY:
                problems.append(f"{where} imports {module}: declare it in pyproject.toml and package.xml, "
                                f"then add it to THIRD_PARTY in {Path(__file__).name}")
                continue
            dist, key = THIRD_PARTY[module]
            if declared is not None and (dist is None or _normalized(dist) not in declared):
                problems.append(f"{where} imports {module}: pyproject.toml does not require {dist} "
                                f"({'dependencies' if folder == 'ehs_ros' else 'dependencies or the extra'})")
            if folder == "bench":
                continue
            if key is None:
                if not re.search(rf"(?<![\w.-]){re.escape(str(dist))}(?![\w-])", comments):
                    problems.append(f"{where} imports {module}: package.xml neither depends on it nor "
                                    f"names {dist} as pip-only")
            elif key not in (keys if folder in ("ehs_ros", "launch") else test_keys):
                problems.append(f"{where} imports {module}: package.xml has no "
                                f"{'exec' if folder in ('ehs_ros', 'launch') else 'exec or test'}_depend {key}")
    assert not problems, "\n".join(problems)


def test_the_declared_distributions_provide_the_modules():
    """THIRD_PARTY's distribution of each module is the one that installs it here (directly,
    or as the ros-jazzy-* wheel that requires the ROS package's own wheel)."""
    import re

    providers = metadata.packages_distributions()
    wrong = []
    for module, (dist, _key) in THIRD_PARTY.items():
        if dist is None or module not in providers and importlib.util.find_spec(module) is None:
            continue  # not installed in this environment (e.g. launch): nothing to compare
        provided_by = {_normalized(d) for d in providers.get(module, [])}
        try:
            requires = metadata.requires(dist) or []
        except metadata.PackageNotFoundError:
            wrong.append(f"{dist} (for {module}) is not installed")
            continue
        required = {_requirement_name(r) for r in requires if not re.search(r"extra\s*==", r)}
        if _normalized(dist) not in provided_by and not required & provided_by:
            wrong.append(f"{module} comes from {sorted(provided_by)}, not from {dist}")
    assert not wrong, "\n".join(wrong)
