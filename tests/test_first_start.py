"""The first start: with an empty compile cache the CLI says, within a second of launch, that it
is compiling and where the cache is; on a terminal it shows which kernel; the run completes and
the next start, warm, says nothing of it. ``omni-server compile`` fills the cache ahead."""

import os
import pty
import select
import subprocess
import sys
import time

from omni_server import first_start

from .conftest import cli_command, run_cli

RUN = ("run", "--duration", "0.5", "--set", "zenoh.enabled=false")
#: Against a cache a cold run filled: the stale kernels of first_start.LEAVES, then of the list
#: with solve_proxy's signature cut short.
STALE = """
from omni_server import first_start
leaves = first_start.load_leaves()
print(first_start.stale_leaves(leaves))
print(first_start.stale_leaves([(m, n, a[1:] if n == "solve_proxy" else a) for m, n, a in leaves]))
"""


def cold_env(cache):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    return {**env, "OMNI_NUMBA_CACHE": str(cache), "PYTHONUNBUFFERED": "1"}


def timed_lines(cmd, env, timeout=600):
    """(seconds after launch, line) of everything ``cmd`` prints on stdout, and its exit code."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines = [(time.monotonic() - t0, line.rstrip("\n")) for line in proc.stdout]
    return lines, proc.wait(timeout=timeout), proc.stderr.read()


def test_a_cold_start_says_so_within_a_second_then_runs_and_the_warm_one_does_not(tmp_path):
    lines, code, err = timed_lines(cli_command(*RUN), cold_env(tmp_path))
    assert code == 0 and err == "", err
    (t_first, first), *rest = lines
    assert first.startswith("compiling the kernels: first start only") and str(tmp_path) in first, first
    assert t_first < 1.0, f"the line came {t_first:.2f} s after launch"
    texts = [text for _, text in rest]
    assert texts[0].startswith("first tick") and any(t.startswith("rate ") for t in texts) and texts[-1].startswith("loop stats: ")
    assert not any("\r" in t or "\033" in t for t in texts), "off a terminal, no progress line"
    assert any(p.name == first_start.STAMP for p in tmp_path.glob("*/*")), "the cache is marked warm"

    # The helper compiled the loop's callees as first_start.LEAVES lists them: had the list gone
    # stale, the loop would have compiled others, and the cache would hold them.
    check = subprocess.run([sys.executable, "-c", STALE], env=cold_env(tmp_path), capture_output=True, text=True)
    as_listed, one_wrong = check.stdout.splitlines()
    assert as_listed == "[]", f"{as_listed} are stale: python -m omni_server.first_start --record ({check.stderr})"
    assert one_wrong == "['omni_server.rendering.proxy.solve_proxy']", "a wrong signature is told apart"

    lines, code, _ = timed_lines(cli_command(*RUN), cold_env(tmp_path))
    assert code == 0 and lines[0][1].startswith("first tick"), lines[:2]


def test_on_a_terminal_the_kernel_being_compiled_is_shown(tmp_path):
    main, child = pty.openpty()
    proc = subprocess.Popen(cli_command(*RUN), env=cold_env(tmp_path), stdin=subprocess.DEVNULL, stdout=child,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    os.close(child)
    seen, deadline = b"", time.monotonic() + 120
    try:
        while b"  compiling " not in seen and time.monotonic() < deadline:
            if select.select([main], [], [], 1.0)[0]:
                seen += os.read(main, 4096)
    finally:
        proc.kill()
        proc.wait()
        os.close(main)
    text = seen.decode(errors="replace")
    assert text.startswith("compiling the kernels: first start only"), text[:200]
    assert "\r\033[K  compiling " in text, text[:400]


def test_the_command_is_found_past_the_global_options():
    assert first_start.command_of(["--config", "run", "--set", "a=1", "replay", "x"]) == "replay"
    assert first_start.command_of(["--set", "a=1", "run"]) == "run"
    assert first_start.command_of(["--help"]) is None


def test_compile_fills_the_cache_and_says_how_long_it_took():
    r = run_cli("compile", timeout=900)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    out = r.stdout.splitlines()
    for job in first_start.JOBS:
        assert any(line.strip().startswith(f"{job}: ") for line in out), out
    assert out[-1].startswith("compiled the kernels in ") and float(out[-1].split()[4]) > 0
    assert first_start.warm()


def test_bench_startup_against_a_revision_that_is_not_there_is_one_line():
    r = run_cli("bench", "startup", "--before", "no-such-revision", timeout=120)
    assert r.returncode == 2 and r.stdout == "", r.stdout
    assert r.stderr.splitlines()[-1].startswith("omni-server: error: --before no-such-revision: no worktree"), r.stderr
    assert "Traceback" not in r.stderr
