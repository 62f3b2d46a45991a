"""The functional core never imports the imperative shell."""

import ast

from .conftest import ROOT

PKG = ROOT / "omni_server"
#: Modules of the core: pure kernels and the constants and errors they use.
CORE = {"kinematics", "tolerances", "errors", "rendering"}
ALLOWED_EXTERNAL = {"numpy", "numba", "math", "__future__", "dataclasses", "typing"}


def violations(path):
    """The imports of one core file that reach outside numpy, numba, math and the core."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [(a.name, 0) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [(node.module or "", node.level)]
        else:
            continue
        for module, level in names:
            parts = module.split(".")
            if level == 0 and parts[0] == "omni_server":
                ok = len(parts) > 1 and parts[1] in CORE
            elif level > 0:
                ok = module == "" or parts[0] in CORE
            else:
                ok = parts[0] in ALLOWED_EXTERNAL
            if not ok:
                found.append(("." * level) + module)
    return found


def core_files():
    for name in CORE:
        if (PKG / f"{name}.py").exists():
            yield PKG / f"{name}.py"
        if (PKG / name).is_dir():
            yield from (PKG / name).rglob("*.py")


def test_core_imports_only_numpy_numba_math_and_the_core():
    files = list(core_files())
    assert PKG / "kinematics.py" in files
    for path in files:
        assert violations(path) == [], path


def test_the_checker_catches_shell_imports(tmp_path):
    bad = tmp_path / "k.py"
    bad.write_text("from .config import load_config\nimport zenoh\nfrom omni_server.drivers import sim\nfrom . import tolerances\n")
    assert violations(bad) == [".config", "zenoh", "omni_server.drivers"]
