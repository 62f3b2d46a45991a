"""Run a module or a script on the omni_server of another checkout (an old revision's worktree).

    python benchmarks/in_tree.py TREE -m omni_server.cli bench servo
    python benchmarks/in_tree.py TREE benchmarks/tick_cost.py RECORDING 5

The tree goes first on sys.path and the editable install's import hook (which serves this
checkout) is taken out, so the tree's omni_server is imported from whatever directory this is run
in; PYTHONPATH alone loses to the current directory for ``python -c`` and ``python -m`` run from
a checkout.
"""

import runpy
import sys

tree, rest = sys.argv[1], sys.argv[2:]
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in (type(f).__module__ + type(f).__name__).lower()]
sys.path.insert(0, tree)
if rest[0] == "-m":
    sys.argv = [rest[1], *rest[2:]]
    runpy.run_module(rest[1], run_name="__main__", alter_sys=True)
else:
    sys.argv = rest
    runpy.run_path(rest[0], run_name="__main__")
