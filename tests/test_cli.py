"""The real ``omni-server`` console script, run as a subprocess."""

import json

import numpy as np

from omni_server import kinematics as kin


def test_workspace_prints_summary_and_writes_png(cli, tmp_path):
    out = tmp_path / "ws.png"
    r = cli("workspace", "--out", out, "--grid", "21", "--json")
    assert r.returncode == 0, r.stderr
    assert "bounding box" in r.stdout and "manipulability" in r.stdout and "near a singularity" in r.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    # The box holds the home pose (which is off this coarse grid, hence the 2 mm slack).
    home = kin.forward(np.zeros(3))
    assert all(lo - 2e-3 <= h <= hi + 2e-3 for lo, h, hi in zip(summary["bbox_min"], home, summary["bbox_max"]))
    assert summary["bbox_max"][0] == -summary["bbox_min"][0]  # symmetric waist limits
    assert 0 < summary["manipulability_min"] < summary["manipulability_max"]


def test_global_options_before_or_after_the_command(cli, tmp_path):
    r1 = cli("--set", "device.L1=0.2", "workspace", "--out", "", "--grid", "9", "--json")
    r2 = cli("workspace", "--set", "device.L1=0.2", "--out", "", "--grid", "9", "--json")
    assert r1.returncode == r2.returncode == 0, r1.stderr + r2.stderr
    assert r1.stdout == r2.stdout
    assert json.loads(r1.stdout.splitlines()[-1]) != json.loads(cli("workspace", "--out", "", "--grid", "9", "--json").stdout.splitlines()[-1])


def test_config_errors_exit_3_with_one_line(cli, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[device]\nmax_force = 9.0\n")
    r = cli("--config", bad, "workspace", "--out", "")
    assert r.returncode == 3
    assert r.stderr.strip().count("\n") == 0
    assert str(bad) in r.stderr and "device.max_force" in r.stderr
    r = cli("workspace", "--set", "device.bogus=1", "--out", "")
    assert r.returncode == 3 and "--set: device.bogus: unknown key" in r.stderr


def test_usage_errors_exit_2(cli):
    assert cli("no-such-command").returncode == 2
    assert cli().returncode == 2


def test_bench_kinematics_prints_the_figures(cli):
    import os

    r = cli("bench", "kinematics", timeout=300, env={**os.environ, "OMNI_BENCH_QUICK": "1"})
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)["kinematics"]
    assert figures["per_tick"]["numba_from_python_ns"]["median_ns"] > 0
    assert figures["batch"]["numba_configs_per_s"] > 0 and figures["batch"]["numpy_configs_per_s"] > 0


def test_bench_servo_prints_both_rates_against_the_bare_loop(cli):
    import os

    r = cli("bench", "servo", timeout=600, env={**os.environ, "OMNI_BENCH_QUICK": "1"})
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)["servo"]
    for rate in ("1kHz", "4kHz"):
        f = figures[rate]
        assert f["servo"]["ticks"] > 0 and f["bare_loop"]["ticks"] > 0
        assert f["ring_records_dropped"] == 0 and f["scene_refresh_hz"] > 0
        # The first second is counted apart: the measured ticks are the block's, after it.
        n, per_block = f["blocks"] * f["rate_hz"], f["block_s"]
        assert n * per_block <= f["servo"]["ticks"] < n * (per_block + 1.0) and f["startup_missed"] >= 0
