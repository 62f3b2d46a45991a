"""Plumbing figures of omni_server at several git revisions, side by side (issue 13).

    python benchmarks/plumbing.py c6f724d HEAD             # compare two revisions
    python benchmarks/plumbing.py c6f724d HEAD --worktree  # last column = the working tree
    python benchmarks/plumbing.py c6f724d HEAD --repo /path/to/repo

Files are read with ``git show REV:path`` and listed with ``git ls-tree -r --name-only REV``
(nothing is checked out); the working tree column reads tracked and untracked, not ignored,
files from disk. Standard library only. What is counted:

1. Entry points: the parameters (every kind, ``self`` included) of each def named servo_tick,
   render, loop_tick, run_rig or resimulate anywhere in omni_server/ (one row per place it is defined;
   methods are named Class.method); the width of the tuple ``Server._args`` returns, and of the
   ARRAYS tuple in drivers/openhaptics.py: literal elements plus starred ones expanded where the
   source says how wide they are (``*x.arrays()``: the tuple every def ``arrays`` returns;
   ``*(... for f in Mesh._fields)``: the namedtuple's fields), otherwise ``*?``.
2. Hand-numbered constants: module-level assignments in omni_server/**/*.py to UPPER_CASE names
   whose value is an int literal, a negative one, a sum of two or more names (dotted allowed) and
   ints (``A + 3``, ``A + rf.N_OUT``), or a tuple of such (each target counts), or ``range(n)``
   unpacked. ``1 << k`` flags, floats and ``COL["x"]`` lookups are not counted; the tick record's
   ``C_*`` offsets are counted apart, whatever their values are written as. Per prefix (the
   text before the first underscore) where a prefix has >= 2 in some column; a "layout" is a
   (module, prefix) pair with >= 2 such constants.
3. Lines (``str.splitlines``) of the main modules, of all omni_server/**/*.py, and of every
   module that is not present in every column (so the table shows where code moved).
4. Imports that run back up a layer: every ``import`` / ``from ... import`` anywhere in a module
   (relative ones resolved; ``from pkg import mod`` is an edge to pkg.mod when that is a module),
   one count per distinct (module, imported) edge; "lazy" when every such import sits in a def.
   omni_server.__main__ importing cli is the entry point and is not counted. importlib calls
   are not seen.
5. Occurrences of the text "DESIGN.md" in the files under omni_server/ and tests/.
6. The longest class and the longest function (lines, decorators excluded), and the classes over
   150 lines, anywhere in omni_server/.
7. Files touched to make a change (``benchmarks/changes/*.patch``: a tick field, a sink, a driver,
   each made for real on a scratch branch, its header saying the change and its base revision):
   the files the patch touches, and whether it applies to its base (``git apply --check`` on a
   scratch index, nothing checked out).
8. With ``--walk``: the configuration's walk while a server is built, run and stopped
   (``benchmarks/config_walk.py``, run on a scratch worktree of each revision): the modules that
   read it, in order, and its climbs, steps to a module of a higher import layer.
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

PKG = "omni_server"
UPPER = re.compile(r"^[A-Z][A-Z0-9_]*$")


class Tree:
    """One column: a git revision, or the working tree when ``rev`` is None."""

    def __init__(self, repo: Path, rev: str | None):
        self.repo, self.rev, self._text, self._modules, self.packages = repo, rev, {}, None, set()
        self.name = "worktree" if rev is None else rev
        if rev is not None:
            try:
                sha = self.git("rev-parse", "--verify", "--short", f"{rev}^{{commit}}").strip()
            except subprocess.CalledProcessError:
                sys.exit(f"plumbing.py: {rev!r} is not a revision of {repo}")
            self.name = sha if rev.startswith(sha) or sha.startswith(rev) else f"{rev} ({sha})"

    def git(self, *args: str) -> str:
        return subprocess.run(["git", "-C", str(self.repo), *args], capture_output=True, text=True, check=True).stdout

    def paths(self, top: str) -> list[str]:
        if self.rev is None:
            out = self.git("ls-files", "--cached", "--others", "--exclude-standard", "--", top)
            return sorted(p for p in out.splitlines() if (self.repo / p).is_file())
        return sorted(self.git("ls-tree", "-r", "--name-only", self.rev, top).splitlines())

    def text(self, path: str) -> str:
        if path not in self._text:
            if self.rev is None:
                data = (self.repo / path).read_bytes()
            else:
                cmd = ["git", "-C", str(self.repo), "show", f"{self.rev}:{path}"]
                data = subprocess.run(cmd, capture_output=True, check=True).stdout
            self._text[path] = data.decode("utf-8", "replace")
        return self._text[path]

    def modules(self) -> dict[str, ast.Module]:
        """Every omni_server module by dotted name, parsed (a file that does not parse is skipped)."""
        if self._modules is None:
            self._modules = {}
            for path in self.paths(PKG):
                if path.endswith(".py"):
                    name = path[:-3].replace("/", ".").removesuffix(".__init__")
                    if path.endswith("/__init__.py"):
                        self.packages.add(name)
                    try:
                        self._modules[name] = ast.parse(self.text(path), path)
                    except SyntaxError as e:
                        print(f"warning: {self.name}: {path} does not parse ({e.msg}, line {e.lineno})", file=sys.stderr)
        return self._modules


def short(module: str) -> str:
    return module.removeprefix(PKG + ".")


# -- 1. entry points ------------------------------------------------------------------------------

def n_params(f: ast.FunctionDef) -> int:
    a = f.args
    return len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None) + (a.kwarg is not None)


def defs(tree: ast.AST, prefix: str = ""):
    """(qualified name, node) of every def and class, nested ones included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            yield prefix + node.name, node
            yield from defs(node, prefix + node.name + ".")
        else:
            yield from defs(node, prefix)


def starred_width(node: ast.expr, modules: dict[str, ast.Module]) -> int | None:
    """How many elements ``*node`` stands for, when the source says; else None."""
    if isinstance(node, ast.Call) and isinstance(node.func, (ast.Attribute, ast.Name)):
        fname = node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id
        widths = {len(r.value.elts) for m in modules.values() for q, f in defs(m) if q.split(".")[-1] == fname
                  and not isinstance(f, ast.ClassDef) for r in ast.walk(f) if isinstance(r, ast.Return)
                  and isinstance(r.value, ast.Tuple) and not any(isinstance(e, ast.Starred) for e in r.value.elts)}
        return widths.pop() if len(widths) == 1 else None
    if isinstance(node, ast.GeneratorExp):
        node = node.generators[0].iter
    if isinstance(node, ast.Attribute) and node.attr == "_fields" and isinstance(node.value, ast.Name):
        for m in modules.values():
            for s in m.body:  # Name = namedtuple("Name", [...])
                if (isinstance(s, ast.Assign) and any(isinstance(t, ast.Name) and t.id == node.value.id for t in s.targets)
                        and isinstance(s.value, ast.Call) and len(s.value.args) > 1
                        and isinstance(s.value.args[1], (ast.List, ast.Tuple))):
                    return len(s.value.args[1].elts)
    return None


def tuple_width(t: ast.Tuple, modules: dict[str, ast.Module]) -> str:
    stars = [starred_width(e.value, modules) for e in t.elts if isinstance(e, ast.Starred)]
    literal = len(t.elts) - len(stars)
    if not stars:
        return str(literal)
    parts = ", ".join(f"*{s if s is not None else '?'}" for s in stars)
    total = literal + sum(s or 0 for s in stars)
    return f"{total}{'+?' if None in stars else ''} ({literal} literal, {parts})"


def entry_points(tree: Tree) -> dict[str, str]:
    modules, rows = tree.modules(), {}
    for fname in ("servo_tick", "render", "loop_tick", "run_rig", "resimulate"):
        for module, m in modules.items():
            for q, f in defs(m):
                if q.split(".")[-1] == fname and not isinstance(f, ast.ClassDef):
                    owner = q.rpartition(".")[0]  # the class (or def) it sits in, if any
                    rows[f"{fname}() params @ {short(module)}{'.' + owner if owner else ''}"] = str(n_params(f))
    width = "-"
    for module, m in modules.items():
        for q, f in defs(m):
            if q.endswith("Server._args"):
                ret = next((r.value for r in ast.walk(f) if isinstance(r, ast.Return) and isinstance(r.value, ast.Tuple)), None)
                width = tuple_width(ret, modules) if ret else "no tuple"
    rows["Server._args() tuple width"] = width
    oh = modules.get(f"{PKG}.drivers.openhaptics")
    arrays = [s.value for s in (oh.body if oh else []) if isinstance(s, ast.Assign) and isinstance(s.value, ast.Tuple)
              and any(isinstance(t, ast.Name) and t.id == "ARRAYS" for t in s.targets)]
    rows["ARRAYS width (drivers/openhaptics.py)"] = tuple_width(arrays[0], modules) if arrays else "-"
    return rows


# -- 2. hand-numbered constants -------------------------------------------------------------------

def is_int(v: ast.expr) -> bool:
    if isinstance(v, ast.UnaryOp) and isinstance(v.op, ast.USub):
        v = v.operand
    return isinstance(v, ast.Constant) and type(v.value) is int


def is_name(v: ast.expr) -> bool:
    return isinstance(v, ast.Name) or (isinstance(v, ast.Attribute) and is_name(v.value))


def terms(v: ast.expr) -> list[ast.expr]:
    if isinstance(v, ast.BinOp) and isinstance(v.op, ast.Add):
        return terms(v.left) + terms(v.right)
    return [v]


def hand_numbered(v: ast.expr) -> bool:
    """An int literal, or a sum of names and ints with a name in it: the kind of value a person keeps in step."""
    t = terms(v)
    return is_int(v) or (len(t) > 1 and all(is_int(x) or is_name(x) for x in t) and any(is_name(x) for x in t))


def numbered(s: ast.stmt) -> list[str]:
    """The names a module-level statement numbers by hand."""
    if isinstance(s, ast.AnnAssign) and s.value is not None:
        pairs = [(s.target, s.value)]
    elif isinstance(s, ast.Assign):
        pairs = [(t, s.value) for t in s.targets]
    else:
        return []
    out = []
    for target, value in pairs:
        if isinstance(target, ast.Tuple) and isinstance(value, ast.Tuple) and len(target.elts) == len(value.elts):
            out += [t.id for t, v in zip(target.elts, value.elts) if isinstance(t, ast.Name) and hand_numbered(v)]
        elif (isinstance(target, ast.Tuple) and isinstance(value, ast.Call) and isinstance(value.func, ast.Name)
              and value.func.id == "range" and all(is_int(a) for a in value.args)):
            out += [t.id for t in target.elts if isinstance(t, ast.Name)]
        elif isinstance(target, ast.Name) and hand_numbered(value):
            out.append(target.id)
    return [n for n in out if UPPER.match(n)]


def constants(tree: Tree) -> tuple[dict[str, str], dict[str, int]]:
    found = [(module, name) for module, m in tree.modules().items() for s in m.body for name in numbered(s)]
    prefixes: dict[str, int] = {}
    per_module: dict[tuple[str, str], int] = {}
    for module, name in found:
        p = name.split("_")[0]
        prefixes[p] = prefixes.get(p, 0) + 1
        per_module[module, p] = per_module.get((module, p), 0) + 1
    layouts = sum(n >= 2 for n in per_module.values())
    # The tick record's offsets were kept by hand as C_* names whatever their values were written as.
    kept = sum(1 for m in tree.modules().values() for s in m.body if isinstance(s, ast.Assign)
               for t in s.targets for n in (t.elts if isinstance(t, ast.Tuple) else [t])
               if isinstance(n, ast.Name) and n.id.startswith("C_"))  # fmt: skip
    return {"hand-numbered constants": str(len(found)), "layouts (module, prefix) with >= 2": str(layouts),
            "record offsets kept by hand (C_*)": str(kept)}, prefixes  # fmt: skip


# -- 3. sizes -------------------------------------------------------------------------------------

MAIN_FILES = ("server.py", "servo/loop.py", "recording/resim.py", "drivers/openhaptics.py", "cli.py", "config.py")


def sizes(tree: Tree) -> dict[str, str]:
    py = [p for p in tree.paths(PKG) if p.endswith(".py")]
    lines = {p: len(tree.text(p).splitlines()) for p in py}
    rows = {f"lines {f}": str(lines.get(f"{PKG}/{f}", "-")) for f in MAIN_FILES}
    rows[f"lines {PKG}/**/*.py"] = f"{sum(lines.values())} ({len(py)} files)"
    rows |= {f"lines {p.removeprefix(PKG + '/')}": str(n) for p, n in lines.items()}  # main() keeps the ones not everywhere
    return rows


# -- 4. imports up a layer ------------------------------------------------------------------------

def under(module: str, *parts: str) -> bool:
    return any(module == f"{PKG}.{p}" or module.startswith(f"{PKG}.{p}.") for p in parts)


ARROWS = {
    "servo -> drivers": lambda a, b: under(a, "servo") and under(b, "drivers"),
    "drivers -> servo": lambda a, b: under(a, "drivers") and under(b, "servo"),
    "recording -> server": lambda a, b: under(a, "recording") and under(b, "server"),
    "rendering/kinematics -> upper": lambda a, b: under(a, "rendering", "kinematics")
    and under(b, "servo", "drivers", "recording", "transport", "server", "cli", "scene"),
    "* -> cli": lambda a, b: under(b, "cli") and a not in (f"{PKG}.__main__", f"{PKG}.cli"),
}


def imported(module: str, node: ast.Import | ast.ImportFrom, tree: Tree) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    modules, base = tree.modules(), node.module or ""
    if node.level:
        package = (module if module in tree.packages else module.rpartition(".")[0]).split(".")
        package = ".".join(package[: len(package) - node.level + 1])
        base = f"{package}.{base}" if base else package
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]


def imports(tree: Tree) -> tuple[dict[str, str], list[str]]:
    modules = tree.modules()
    edges: dict[tuple[str, str], bool] = {}  # (module, imported) -> every occurrence is inside a def
    for module, m in modules.items():
        in_def = {id(n) for f in ast.walk(m) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) for n in ast.walk(f)}
        for node in ast.walk(m):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in imported(module, node, tree):
                    if target.startswith(PKG):
                        edges[module, target] = edges.get((module, target), True) and id(node) in in_def
    rows, lines = {}, []
    for arrow, test in ARROWS.items():
        hits = sorted(e for e in edges if test(*e))
        rows[f"imports {arrow}"] = str(len(hits))
        lines += [f"  {arrow:30} {short(a)} -> {short(b)}{' (lazy)' if edges[a, b] else ''}" for a, b in hits]
    rows["imports up a layer, total"] = str(len(lines))
    return rows, lines


# -- 5. DESIGN.md ---------------------------------------------------------------------------------

def design_refs(tree: Tree) -> dict[str, str]:
    counts = [tree.text(p).count("DESIGN.md") for p in tree.paths(PKG) + tree.paths("tests")]
    return {"DESIGN.md references (omni_server/, tests/)": f"{sum(counts)} in {sum(c > 0 for c in counts)} files"}


# -- 6. longest ----------------------------------------------------------------------------------

def longest(tree: Tree) -> dict[str, str]:
    spans = {"class": [], "function": []}
    for module, m in tree.modules().items():
        for q, node in defs(m):
            kind = "class" if isinstance(node, ast.ClassDef) else "function"
            spans[kind].append((node.end_lineno - node.lineno + 1, f"{short(module)}.{q}"))
    rows = {}
    for kind, found in spans.items():
        n, name = max(found) if found else (0, "-")
        rows[f"longest {kind}"] = f"{name} ({n})"
    rows["classes over 150 lines"] = str(sum(n > 150 for n, _ in spans["class"]))
    return rows


# -- 7. changes -----------------------------------------------------------------------------------

def patch_header(text: str) -> dict[str, str]:
    """The ``Key: value`` lines before a patch's first diff."""
    head = text.split("\ndiff --git", 1)[0]
    return {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in head.splitlines()) if v}


def changes(repo: Path) -> dict[str, list[str]]:
    rows = {}
    for path in sorted((repo / "benchmarks" / "changes").glob("*.patch")):
        text = path.read_text()
        head = patch_header(text)
        files = sorted(set(re.findall(r"^diff --git a/(\S+) b/", text, flags=re.M)))
        with tempfile.TemporaryDirectory() as scratch:
            env = {"GIT_INDEX_FILE": str(Path(scratch) / "index"), "PATH": "/usr/bin:/bin"}
            git = ["git", "-C", str(repo)]
            ok = (subprocess.run([*git, "read-tree", head.get("base", "HEAD")], env=env, capture_output=True).returncode == 0
                  and subprocess.run([*git, "apply", "--cached", "--check", str(path)], env=env, capture_output=True).returncode == 0)
        code = sum(f.startswith(PKG + "/") for f in files)
        tests = sum(f.startswith("tests/") for f in files)
        counts = f"{len(files)} ({code} code, {tests} tests, {len(files) - code - tests} other)"
        rows[path.stem] = [head.get("change", "?"), head.get("base", "?"), counts, "yes" if ok else "NO", " ".join(files)]
    return rows


# -- 8. the config's walk -------------------------------------------------------------------------

def walk(tree: Tree) -> dict[str, str]:
    """Run benchmarks/config_walk.py on the tree (a scratch worktree for a revision)."""
    script = tree.repo / "benchmarks" / "config_walk.py"
    with tempfile.TemporaryDirectory() as scratch:
        where = tree.repo
        if tree.rev is not None:
            where = Path(scratch) / "tree"
            tree.git("worktree", "add", "--detach", "-q", str(where), tree.rev)
        try:
            run = subprocess.run([sys.executable, str(script), str(where)], capture_output=True, text=True, cwd=scratch)
        finally:
            if tree.rev is not None:
                tree.git("worktree", "remove", "--force", str(where))
    if run.returncode != 0:
        return {"config walk": f"failed: {run.stderr.strip().splitlines()[-1:]}"}
    found = json.loads(run.stdout.strip().splitlines()[-1])
    return {"config walk": " > ".join(found["walk"]), "climbs": str(found["climbs"]), "config reads": str(found["reads"])}


# -- output ---------------------------------------------------------------------------------------

def table(title: str, columns: list[str], rows: dict[str, list[str]], note: str = "") -> None:
    width = max(map(len, [title, *rows]))
    cw = [max(len(c), *(len(r[i]) for r in rows.values())) if rows else len(c) for i, c in enumerate(columns)]
    print(f"\n{title:{width}} | " + " | ".join(f"{c:>{w}}" for c, w in zip(columns, cw)))
    print("-" * width + "-+-" + "-+-".join("-" * w for w in cw))
    for label, cells in rows.items():
        print(f"{label:{width}} | " + " | ".join(f"{c:>{w}}" for c, w in zip(cells, cw)))
    if note:
        print(note)


def side_by_side(per_tree: list[dict[str, str]]) -> dict[str, list[str]]:
    labels = list(dict.fromkeys(k for d in per_tree for k in d))
    return {k: [d.get(k, "-") for d in per_tree] for k in labels}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("revs", nargs="+", help="git revisions, one column each")
    ap.add_argument("--worktree", action="store_true", help="add a last column for the working tree")
    ap.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--walk", action="store_true", help="8: run a server of each column (compiles its loop: minutes)")
    args = ap.parse_args()
    trees = [Tree(args.repo, r) for r in args.revs] + ([Tree(args.repo, None)] if args.worktree else [])
    cols = [t.name for t in trees]

    table("1. entry points (parameters, tuple widths)", cols, side_by_side([entry_points(t) for t in trees]),
          "   params: every parameter as declared (self included); width: literal elements + starred ones,\n"
          "   *n = a starred element the source says is n wide (*x.arrays() -> its return tuple, Mesh._fields)")

    counted = [constants(t) for t in trees]
    table("2. hand-numbered constants", cols, side_by_side([c[0] for c in counted]),
          "   module-level UPPER_CASE = int, -int, a sum of names and ints, a tuple of these, or range(n) unpacked")
    prefixes = sorted({p for _, ps in counted for p, n in ps.items() if n >= 2})
    table("2b. by prefix (>= 2 in some column)", cols, {p: [str(ps.get(p, 0)) for _, ps in counted] for p in prefixes})

    size_rows = side_by_side([sizes(t) for t in trees])
    keep = {f"lines {f}" for f in MAIN_FILES}
    table("3. lines (+ modules not in every column)", cols,
          {k: v for k, v in size_rows.items() if k in keep or "**" in k or "-" in v})

    found = [imports(t) for t in trees]
    table("4. imports that run back up a layer (distinct edges)", cols, side_by_side([f[0] for f in found]),
          "   upper = servo, drivers, recording, transport, server, cli, scene; __main__ -> cli not counted")

    table("5. references", cols, side_by_side([design_refs(t) for t in trees]))

    table("6. longest class and function (lines)", cols, side_by_side([longest(t) for t in trees]))

    table("7. files touched by a change (benchmarks/changes)", ["change", "base", "files", "applies", "which"], changes(args.repo))

    if args.walk:
        walks = [walk(t) for t in trees]
        table("8. the config's walk (climbs: steps up an import layer)", cols,
              {k: v for k, v in side_by_side(walks).items() if k != "config walk"})  # fmt: skip
        for name, w in zip(cols, walks):
            print(f"\nconfig walk at {name}: {w['config walk']}")

    for name, (_, lines) in zip(cols, found):
        print(f"\nimports up a layer at {name}:")
        print("\n".join(lines) if lines else "  none")


if __name__ == "__main__":
    main()
