import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args, timeout=120, env=None, **kw) -> subprocess.CompletedProcess:
    """Run the installed ``omni-server`` console script as a subprocess."""
    exe = Path(sys.executable).with_name("omni-server")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "omni_server"]
    env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
    return subprocess.run([*cmd, *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env, **kw)


@pytest.fixture
def cli():
    return run_cli
