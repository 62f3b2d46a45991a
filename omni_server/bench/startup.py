"""The start: ``run --duration 1`` (zenoh off) as a newcomer starts it, with an empty compile
cache (cold) and again with the cache it filled (warm), ``REPEATS`` times each. Each start is
timed from its process's launch to its first line, its first status line (``rate ... Hz | ...``)
and its exit.

With ``--before REV`` the same starts of the package at git revision REV (a worktree of this
repository, imported ahead of the installed package) run side by side, alternating with today's,
so both see the same machine.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..config import Config
from ..errors import UsageError

REPEATS = 3
ROOT = Path(__file__).resolve().parents[2]


def start(cache: Path, cwd: Path, pythonpath: str | None, timeout_s: float = 900.0) -> dict:
    """One ``run --duration 1`` with the compile cache in ``cache``: seconds from launch to the
    first line, the first status line and the exit."""
    env = {**os.environ, "OMNI_NUMBA_CACHE": str(cache), "PYTHONUNBUFFERED": "1"}
    env.pop("NUMBA_CACHE_DIR", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, "-m", "omni_server", "run", "--duration", "1", "--set", "zenoh.enabled=false"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    first = status = None
    for line in proc.stdout:
        now = time.monotonic() - t0
        first = now if first is None else first
        if status is None and line.startswith("rate "):
            status = now
        if now > timeout_s:
            proc.kill()
            break
    code = proc.wait()
    return {"first_line_s": first, "first_status_s": status, "exit_s": time.monotonic() - t0, "exit_code": code}


def _worktree(rev: str, into: Path) -> Path:
    path = into / "before"
    made = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev], capture_output=True, text=True)
    if made.returncode != 0:
        reason = (made.stderr.strip().splitlines() or ["git worktree add failed"])[-1]
        raise UsageError("--before", rev, f"no worktree of this repository at that revision ({reason[:200]})")
    return path


def _summary(samples: list[dict]) -> dict:
    def median(key):
        values = [s[key] for s in samples if s[key] is not None]
        return float(np.median(values)) if values else None

    return {"first_line_s": median("first_line_s"), "first_status_s": median("first_status_s"),
            "runs": [round(s["first_status_s"], 2) if s["first_status_s"] is not None else None for s in samples],
            "exit_codes": sorted({s["exit_code"] for s in samples})}  # fmt: skip


def run(config: Config, args) -> dict:
    before = getattr(args, "before", None)
    versions = {"after": (ROOT, None)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if before:
            tree = _worktree(before, tmp)
            versions = {"before": (tree, str(tree)), **versions}
        try:
            samples = {(v, kind): [] for v in versions for kind in ("cold", "warm")}
            for k in range(REPEATS):
                for version, (cwd, path) in versions.items():
                    cache = tmp / f"cache-{version}-{k}"  # empty: nothing compiled yet
                    samples[version, "cold"].append(start(cache, cwd, path))
                    samples[version, "warm"].append(start(cache, cwd, path))
                    print(f"  {version} {k + 1}/{REPEATS}: cold {samples[version, 'cold'][-1]['first_status_s']}, "
                          f"warm {samples[version, 'warm'][-1]['first_status_s']}", file=sys.stderr, flush=True)  # fmt: skip
        finally:
            if before:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "before")], capture_output=True)
    out = {f"{version}_{kind}": _summary(s) for (version, kind), s in samples.items()}
    out["cpus"] = os.cpu_count()
    if before and out["before_cold"]["first_status_s"] and out["after_cold"]["first_status_s"]:
        out["cold_ratio_before_to_after"] = out["before_cold"]["first_status_s"] / out["after_cold"]["first_status_s"]
    return out
