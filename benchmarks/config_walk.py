"""The configuration's walk through the code while a server is built, started and stopped.

    python benchmarks/config_walk.py [TREE]     # TREE: a checkout of omni_server (default: this one)

Every read of a field of the configuration (``Config`` and every section dataclass under it) is
noted with the module that reads it. The walk is that sequence of modules, a module read from
twice in a row counted once. Each module's layer is its depth in the package's import graph
(module-level imports only: a module that imports nothing of the package is layer 0), and a climb
is a step of the walk to a module of a higher layer than the one before. Prints one JSON line:
{"walk": [...], "layers": {...}, "climbs": n, "reads": n}.

The server runs the simulated device for 0.05 s with zenoh off; a cold numba cache compiles the
loop first (40-60 s for a tree whose cache is cold).
"""

from __future__ import annotations

import ast
import dataclasses
import json
import sys
from pathlib import Path

PKG = "omni_server"


def use_tree(tree: Path) -> None:
    """Import omni_server from ``tree``: the editable install's finder would win over sys.path."""
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in (type(f).__module__ + type(f).__name__).lower()]
    sys.path.insert(0, str(tree))


def layers(tree: Path) -> dict[str, int]:
    """Each module's depth in the import graph of its module-level imports."""
    imports: dict[str, set[str]] = {}
    for path in (tree / PKG).rglob("*.py"):
        name = ".".join(path.relative_to(tree).with_suffix("").parts).removesuffix(".__init__")
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        found = set()
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module.split(".") if node.module else []
                if node.level:
                    base = package[: len(package) - node.level + 1] + base
                found |= {".".join(base + [a.name]) for a in node.names} | {".".join(base)}
        imports[name] = {m for m in found if m.startswith(PKG + ".")}
    depth: dict[str, int] = {}

    def of(m: str, seen=()) -> int:
        if m not in depth:
            below = [of(i, seen + (m,)) for i in imports.get(m, ()) if i in imports and i != m and i not in seen]
            depth[m] = 1 + max(below) if below else 0
        return depth[m]

    return {m: of(m) for m in imports}


def sections(cls, found: set) -> set:
    """``cls`` and every dataclass among its fields' types, recursively."""
    if dataclasses.is_dataclass(cls) and cls not in found:
        found.add(cls)
        for f in dataclasses.fields(cls):
            t = f.type if isinstance(f.type, type) else None
            if t is None:  # postponed annotations: look the name up in the class's module
                t = getattr(sys.modules[cls.__module__], str(f.type), None)
            sections(t, found)
    return found


def main() -> None:
    tree = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]).resolve()
    use_tree(tree)
    from omni_server.config import Config, load_config
    from omni_server.server import Server

    walk: list[str] = []
    reads = [0]
    for cls in sections(Config, set()):
        original = cls.__getattribute__

        def noted(self, name, _original=original):
            if not name.startswith("__"):
                caller = sys._getframe(1).f_globals.get("__name__", "")
                if caller.startswith(PKG) and not caller.startswith((f"{PKG}.config", f"{PKG}.setting")):
                    reads[0] += 1
                    if not walk or walk[-1] != caller:
                        walk.append(caller)
            return _original(self, name)

        cls.__getattribute__ = noted
    config = load_config(None, ["zenoh.enabled=false"])
    server = Server(config)
    server.start(duration_s=0.05)
    server.wait(30.0)
    server.stop()
    depth = layers(tree)
    short = [m.removeprefix(PKG + ".") for m in walk]
    climbs = sum(1 for a, b in zip(walk, walk[1:]) if depth.get(b, 0) > depth.get(a, 0))
    print(json.dumps({"walk": short, "layers": {m.removeprefix(PKG + "."): depth.get(m, 0) for m in walk},
                      "climbs": climbs, "reads": reads[0]}))  # fmt: skip


if __name__ == "__main__":
    main()
