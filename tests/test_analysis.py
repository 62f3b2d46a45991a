"""Recording analysis: summary numbers against closed forms, and figures of real recordings."""

import json
import time

import numpy as np
import pytest

from omni_server import faults
from omni_server import kinematics as kin
from omni_server.analysis import recording as analysis
from omni_server.servo.record import TICK_DTYPE

from .conftest import ROOT, run_cli_all

RATE = 1000.0
ARM = kin.OMNI


def make_records(q, qdot, x, xdot) -> np.ndarray:
    """Tick records at RATE with the given kinematics, out of contact, on time."""
    rec = np.zeros(len(q), TICK_DTYPE)
    rec["tick"] = np.arange(len(q))
    rec["t_ns"] = 5_000_000_000 + rec["tick"] * int(1e9 / RATE)
    rec["q"], rec["qdot"], rec["x"], rec["xdot"] = q, qdot, x, xdot
    rec["object"] = -1
    rec["manipulability"] = kin.manipulability(q, ARM)
    return rec


# A shoulder sweep: theta2 turns at OMEGA with theta1 and (absolute) theta3 held, so the forearm
# translates and the tip runs on a circle of radius L1 at speed L1 OMEGA (eq. 2).
T1, T3, T2_0, OMEGA, T_END = 0.2, 0.3, 0.3, 0.15, 4.0


@pytest.fixture(scope="module")
def sweep():
    t = np.arange(0.0, T_END + 0.5 / RATE, 1.0 / RATE)
    t2 = T2_0 + OMEGA * t
    L1, L2, L3, L4 = ARM.L1, ARM.L2, ARM.L3, ARM.L4
    s1, c1, s2, c2, s3, c3 = np.sin(T1), np.cos(T1), np.sin(t2), np.cos(t2), np.sin(T3), np.cos(T3)
    reach = L1 * c2 + L2 * s3
    x = np.stack([-s1 * reach, L3 - L2 * c3 + L1 * s2, -L4 + c1 * reach], axis=1)
    xdot = OMEGA * L1 * np.stack([s1 * s2, c2, -c1 * s2], axis=1)  # d/dt of the above
    q = np.stack([np.full_like(t, T1), t2, np.full_like(t, T3)], axis=1)
    qdot = np.tile([0.0, OMEGA, 0.0], (len(t), 1))
    rec = make_records(q, qdot, x, xdot)
    rec["flags"][1000:2500] |= faults.CONTACT  # 1.5 s in contact
    rec["force"][1000:2500, 1] = np.linspace(0.0, 2.0, 1500)
    rec["force"][1000:2500, 0] = 0.1
    rec["period_error_ns"][[100, 200, 300]] = 1_500_000  # three late ticks
    rec = np.delete(rec, [3000, 3001])  # two lost records
    return rec, analysis.summarize(rec, ARM, RATE)


def det_closed_form(t2):
    """|det J| as docs/architecture.md gives it: L1 L2 (L1 c2 + L2 s3) |cos(theta2 - theta3)|."""
    return ARM.L1 * ARM.L2 * (ARM.L1 * np.cos(t2) + ARM.L2 * np.sin(T3)) * np.abs(np.cos(t2 - T3))


def test_sweep_timing_contact_and_force(sweep):
    _, s = sweep
    assert s["duration_s"] == pytest.approx(T_END, rel=1e-9)
    assert s["ticks"] == 4001 - 2
    assert (s["late_ticks"], s["missing_ticks"], s["deadlines_missed"]) == (3, 2, 5)
    assert s["time_in_contact_s"] == pytest.approx(1.5, rel=1e-9)
    assert s["contacts"] == 1
    assert s["max_force_n"] == pytest.approx(np.hypot(2.0, 0.1), rel=1e-9)


def test_sweep_path_speed_and_jerk_in_closed_form(sweep):
    _, s = sweep
    assert s["path_length_m"] == pytest.approx(ARM.L1 * OMEGA * T_END, rel=1e-3)
    assert s["mean_speed_m_s"] == pytest.approx(ARM.L1 * OMEGA, rel=1e-3)
    # Uniform circular motion: |jerk| = r omega^3; normalised jerk = (omega T)^2 / sqrt(2).
    assert s["rms_jerk_m_s3"] == pytest.approx(ARM.L1 * OMEGA**3, rel=1e-2)
    assert s["normalised_jerk"] == pytest.approx((OMEGA * T_END) ** 2 / np.sqrt(2), rel=1e-2)
    assert s["pauses"] == 0 and s["pause_time_s"] == 0.0
    assert s["tremor_rms_m"] < 1e-6


def test_sweep_manipulability_and_validation(sweep):
    rec, s = sweep
    t2_end = T2_0 + OMEGA * T_END
    # det J falls monotonically over the sweep: largest at the start, smallest at the end.
    assert s["manipulability_max"] == pytest.approx(det_closed_form(T2_0), rel=1e-9)
    assert s["manipulability_min"] == pytest.approx(det_closed_form(t2_end), rel=1e-9)
    grid = np.linspace(T2_0, t2_end, 100_001)
    assert s["manipulability_mean"] == pytest.approx(det_closed_form(grid).mean(), rel=1e-3)
    assert s["near_singular_s"] == 0.0
    # x and xdot were written from the closed forms above, not from the kinematics module.
    assert s["fk_max_m"] < 1e-15
    assert s["fkmp_roundtrip_max_m"] < 1e-12 and s["fkmp_unreachable"] == 0
    assert s["fkmv_max_m_s"] < 1e-15
    json.dumps(s)  # serialisable as it stands
    assert set(s["motor_metrics"]) <= set(s)


def test_the_tick_clock_ignores_a_stalled_wall_clock(sweep):
    rec, wall = sweep
    stalled = rec.copy()
    stalled["t_ns"][2000:] += 50_000_000  # the loop stalled 50 ms; a simulated arm did not move meanwhile
    s = analysis.summarize(stalled, ARM, RATE, time_base="tick")
    assert s["time_base"] == "tick" and s["duration_s"] == pytest.approx(T_END, rel=1e-9)
    for key in ("path_length_m", "mean_speed_m_s", "rms_jerk_m_s3", "normalised_jerk"):
        assert s[key] == pytest.approx(wall[key], rel=1e-6), key
    assert analysis.summarize(stalled, ARM, RATE)["duration_s"] == pytest.approx(T_END + 0.05, rel=1e-9)
    with pytest.raises(ValueError, match="time_base"):
        analysis.summarize(stalled, ARM, RATE, time_base="sim")


def line_records(tremor_m: float = 0.0, tremor_hz: float = 6.0):
    """A straight 60 mm line in 6 s at constant speed, with an optional sinusoidal tremor along y."""
    t = np.arange(0.0, 6.0 + 0.5 / RATE, 1.0 / RATE)
    p0, p1 = np.array([-0.03, -0.03, -0.05]), np.array([0.03, -0.03, -0.05])
    x = p0 + (p1 - p0) * (t / 6.0)[:, None]
    xdot = np.tile((p1 - p0) / 6.0, (len(t), 1))
    x[:, 1] += tremor_m * np.sin(2 * np.pi * tremor_hz * t)
    xdot[:, 1] += tremor_m * 2 * np.pi * tremor_hz * np.cos(2 * np.pi * tremor_hz * t)
    q, ok = kin.inverse(x, ARM)
    assert ok.all()
    qdot, _ = kin.joint_velocity(q, xdot, ARM)
    return make_records(q, qdot, x, xdot)


def test_a_straight_line_has_no_jerk_and_a_tremor_has_its_closed_form():
    amp, freq = 0.001, 6.0
    line = analysis.summarize(line_records(), ARM, RATE)
    shaky = analysis.summarize(line_records(amp, freq), ARM, RATE)
    assert line["path_length_m"] == pytest.approx(0.06, rel=1e-3)
    assert line["mean_speed_m_s"] == pytest.approx(0.01, rel=1e-3)
    w = 2 * np.pi * freq
    # x = A sin(w t): rms jerk A w^3 / sqrt(2) and 4-12 Hz band RMS A / sqrt(2).
    assert shaky["rms_jerk_m_s3"] == pytest.approx(amp * w**3 / np.sqrt(2), rel=1e-2)
    assert shaky["tremor_rms_m"] == pytest.approx(amp / np.sqrt(2), rel=1e-2)
    assert line["rms_jerk_m_s3"] < 1e-6 * shaky["rms_jerk_m_s3"]
    assert line["tremor_rms_m"] < 1e-4 * shaky["tremor_rms_m"]
    assert shaky["normalised_jerk"] > 1e3 * line["normalised_jerk"]
    # The tremor alone travels 2 A w / pi per second.
    assert shaky["path_length_m"] > 2 * amp * w / np.pi * 6.0
    assert shaky["fkmv_max_m_s"] < 1e-9 and shaky["fkmp_roundtrip_max_m"] < 1e-12


def test_a_hesitation_counts_as_one_pause_even_while_trembling():
    t = np.arange(0.0, 6.0 + 0.5 / RATE, 1.0 / RATE)
    # 20 mm/s, stopped from 2.5 s to 3.5 s, with a 1 mm 6 Hz tremor throughout.
    s = 0.02 * (np.minimum(t, 2.5) + np.maximum(t - 3.5, 0.0))
    x = np.stack([-0.03 + s, -0.03 + 0.001 * np.sin(2 * np.pi * 6.0 * t), np.full_like(t, -0.05)], axis=1)
    q, _ = kin.inverse(x, ARM)
    summary = analysis.summarize(make_records(q, np.zeros_like(q), x, np.zeros_like(x)), ARM, RATE)
    assert summary["pauses"] == 1
    assert summary["pause_time_s"] == pytest.approx(1.0, abs=0.15)


# --------------------------------------------------------------------------------------------
# Real recordings from the CLI: the labyrinth (paper experiment 2), healthy and impaired.
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def labyrinth(tmp_path_factory):
    root = tmp_path_factory.mktemp("labyrinth")
    out, operators = {}, ("healthy", "impaired")
    runs = [("run", "--scene", ROOT / "scenes" / "labyrinth.toml", "--script", "labyrinth", "--operator", operator, "--duration", "8",
             "--record", root / f"{operator}.mcap", "--set", "zenoh.enabled=false") for operator in operators]  # fmt: skip
    for r in run_cli_all(runs, timeout=300):  # side by side: each is 8 s of real time
        assert r.returncode == 0, r.stderr[-2000:]
    for operator in operators:
        path = root / f"{operator}.mcap"
        start = time.perf_counter()
        summary = analysis.analyze(path, root / operator)
        out[operator] = (summary, root / operator, time.perf_counter() - start)
    return out


@pytest.mark.parametrize("operator", ["healthy", "impaired"])
def test_analyze_writes_every_figure_and_the_summary(labyrinth, operator):
    summary, out_dir, seconds = labyrinth[operator]
    assert seconds < 30
    assert summary["figures"] == list(analysis.FIGURES.values())
    for name in analysis.FIGURES.values():
        data = (out_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
    on_disk = json.loads((out_dir / "summary.json").read_text())
    assert on_disk == summary
    for key in ("duration_s", "ticks", "deadlines_missed", "path_length_m", "mean_speed_m_s", "time_in_contact_s",
                "max_force_n", "manipulability_min", "manipulability_mean", "manipulability_max",
                "fkmp_roundtrip_max_m", "fk_max_m", "fkmv_max_m_s", "motor_metrics", "units", *summary["motor_metrics"]):
        assert key in summary, key  # fmt: skip
    assert summary["scene"] == "labyrinth" and "scene_error" not in summary
    assert summary["duration_s"] == pytest.approx(8.0, abs=0.5)
    assert summary["time_in_contact_s"] > 1.0 and summary["max_force_n"] > 0.1
    # The server computes x = FKMP(q) and xdot = J qdot itself (eqs. 2, 14).
    assert summary["fk_max_m"] < 1e-12 and summary["fkmv_max_m_s"] < 1e-9
    assert summary["fkmp_roundtrip_max_m"] < 1e-9


def test_the_impaired_operator_scores_worse(labyrinth):
    healthy, impaired = labyrinth["healthy"][0], labyrinth["impaired"][0]
    assert impaired["path_length_m"] > 1.2 * healthy["path_length_m"]
    assert impaired["rms_jerk_m_s3"] > 2 * healthy["rms_jerk_m_s3"]
    assert impaired["normalised_jerk"] > 2 * healthy["normalised_jerk"]
    assert impaired["tremor_rms_m"] > 3 * healthy["tremor_rms_m"]
    assert healthy["pauses"] == 0 and impaired["pauses"] >= 2
