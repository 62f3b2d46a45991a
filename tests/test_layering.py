"""The functional core never imports the imperative shell, and the shell's packages keep their
order: the servo reaches drivers only through their interface, recordings never reach the server."""

import ast

from .conftest import ROOT

PKG = ROOT / "omni_server"
#: Modules of the core: pure kernels and the constants and errors they use.
CORE = {"arm", "kinematics", "tolerances", "errors", "faults", "rendering", "words"}
ALLOWED_EXTERNAL = {"numpy", "numba", "math", "__future__", "collections", "dataclasses", "typing"}


def imported(path, package):
    """The absolute names of the modules one file imports (relative imports resolved)."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [(a.name, 0) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [(node.module, node.level)]
        elif isinstance(node, ast.ImportFrom):
            names = [(a.name, node.level) for a in node.names]
        else:
            continue
        for module, level in names:
            parts = module.split(".") if module else []
            if level > 0:
                parts = list(package[: len(package) - level + 1]) + parts
            yield ".".join(parts)


def violations(path, package=("omni_server",)):
    """The imports of one core file that reach outside numpy, numba, math and the core.

    ``package`` is the file's package, e.g. ("omni_server", "rendering"), to resolve relative imports.
    """
    found = []
    for module in imported(path, package):
        parts = module.split(".")
        if parts[0] == "omni_server":
            ok = len(parts) == 1 or parts[1] in CORE
        else:
            ok = parts[0] in ALLOWED_EXTERNAL
        if not ok:
            found.append(module)
    return found


def core_files():
    """(path, package) of every core module."""
    for name in CORE:
        if (PKG / f"{name}.py").exists():
            yield PKG / f"{name}.py", ("omni_server",)
        if (PKG / name).is_dir():
            for f in (PKG / name).rglob("*.py"):
                yield f, ("omni_server", *f.relative_to(PKG).parent.parts)


def test_core_imports_only_numpy_numba_math_and_the_core():
    files = list(core_files())
    assert (PKG / "kinematics.py", ("omni_server",)) in files
    assert any(p.parent.name == "rendering" for p, _ in files)
    for path, package in files:
        assert violations(path, package) == [], path


def test_the_checker_catches_shell_imports(tmp_path):
    top = tmp_path / "k.py"
    top.write_text("from .config import load_config\nimport zenoh\nfrom omni_server.drivers import sim\nfrom . import tolerances\n")
    assert violations(top) == ["omni_server.config", "zenoh", "omni_server.drivers"]
    nested = tmp_path / "r.py"
    nested.write_text("from ..scene import query\nfrom .geometry import dot\nfrom .. import faults, config\nfrom ..servo.loop import run_loop\n")
    assert violations(nested, ("omni_server", "rendering")) == ["omni_server.scene", "omni_server.config", "omni_server.servo.loop"]


def package_files(name):
    for f in (PKG / name).rglob("*.py"):
        yield f, ("omni_server", *f.relative_to(PKG).parent.parts)


#: What of ``drivers`` the servo may import: the interface, not any one driver.
DRIVER_INTERFACE = {"omni_server.drivers.base", "omni_server.drivers.dispatch"}


def test_the_servo_reaches_drivers_only_through_their_interface():
    seen = set()
    for path, package in package_files("servo"):
        for module in imported(path, package):
            if module.startswith("omni_server.drivers"):
                seen.add(module)
                assert module in DRIVER_INTERFACE, f"{path.name} imports {module}"
    assert "omni_server.drivers.dispatch" in seen  # the check looked at the loop


def test_recordings_never_reach_the_server():
    for path, package in package_files("recording"):
        for module in imported(path, package):
            assert module != "omni_server.server", f"{path.name} imports the server"


def test_the_driver_interface_lists_every_driver_kernel_in_one_place():
    # One if-chain: only dispatch.py imports the drivers' kernels among the packages below the CLI.
    for package in ("servo", "recording", "transport", "scene"):
        for path, pkg in package_files(package):
            for module in imported(path, pkg):
                assert module not in {"omni_server.drivers.sim", "omni_server.drivers.openhaptics_kernels"}, path


def test_drivers_never_import_the_servo():
    for path, package in package_files("drivers"):
        for module in imported(path, package):
            assert not module.startswith("omni_server.servo"), f"{path.name} imports {module}"


def test_a_client_and_the_cli_start_without_the_server_side():
    # Every client command and every refusal of the CLI imported trimesh through the bridge (1 s of
    # each process's 1.5 s): a client needs the session settings and the wire format only.
    import subprocess
    import sys

    probe = "import sys, omni_server.client, omni_server.cli; print(sorted(sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    for module in ("trimesh", "omni_server.scene", "omni_server.commands", "omni_server.server", "omni_server.transport.bridge"):
        assert f"'{module}'" not in loaded, module
    assert "'omni_server.transport.session'" in loaded  # the check saw the client's imports
    # The CLI alone, whose every refusal of its arguments comes before a command's imports, loads
    # no compiler either (the configuration's arm is arm.py's).
    alone = subprocess.run([sys.executable, "-c", "import sys, omni_server.cli; print(sorted(sys.modules))"], capture_output=True, text=True,
                           check=True).stdout  # fmt: skip
    assert "'numba'" not in alone and "'omni_server.config'" in alone
    # A recording is read before the scene's and the loop's imports: a bad file is told at once.
    probe = "import sys, omni_server.recording.playback, omni_server.recording.recover, omni_server.analysis.recording; print(sorted(sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert "'trimesh'" not in loaded and "'omni_server.recording.reader'" in loaded
