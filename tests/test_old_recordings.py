"""Recordings made by older versions of the code still re-simulate bit for bit with this one."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from omni_server.recording.reader import read

from .conftest import run_cli

# Made before the loop's plumbing was refactored (commit c6f724d; see data/README.md): the
# refactor must not change a single bit of what the servo kernel computes from the same inputs.
BEFORE_THE_PLUMBING_REFACTOR = Path(__file__).parent / "data" / "recorded_before_the_plumbing_refactor.mcap"


def test_a_recording_from_before_the_plumbing_refactor_resimulates_bit_for_bit(tmp_path):
    recorded = read(BEFORE_THE_PLUMBING_REFACTOR)[0]
    # A file with no contact would re-simulate exactly even if rendering had changed.
    assert len(recorded) > 1000 and np.count_nonzero(recorded["object"] >= 0) > 1000, "in contact much of the run"
    assert np.linalg.norm(recorded["force"], axis=1).max() > 0.5, "pushes on what it touches"
    out = tmp_path / "again.mcap"
    r = run_cli("replay", BEFORE_THE_PLUMBING_REFACTOR, "--resimulate", "--record", out, timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.splitlines()[-1])
    assert result["bit_exact"] is True and result["forces_identical"] == result["ticks"] == len(recorded), result
    again = read(out)[0]
    assert len(again) == len(recorded)
    for name in (n for n in recorded.dtype.names if n != "compute_ns"):
        assert np.array_equal(recorded[name], again[name], equal_nan=True), name


def test_info_analyze_and_recover_still_read_a_recording_of_column_batches(tmp_path):
    # The tick channel was 100-record column batches (omni_server.columns/1) before it became a
    # ROS 2 message a tick; that file must read as it did.
    recorded = read(BEFORE_THE_PLUMBING_REFACTOR)[0]
    assert len(recorded) == 3050 and np.array_equal(recorded["tick"], np.arange(3050))
    info = run_cli("info", BEFORE_THE_PLUMBING_REFACTOR, timeout=120)
    assert info.returncode == 0, info.stderr
    d = json.loads(info.stdout)
    assert d["ticks"] == 3050 and d["channels"]["/omni0/ticks"] == 31 and d["gaps"]["missing_records"] == []
    analysis = run_cli("analyze", BEFORE_THE_PLUMBING_REFACTOR, "--out", tmp_path / "figures", timeout=300)
    assert analysis.returncode == 0, analysis.stderr
    assert any((tmp_path / "figures").glob("*.png"))
    out = tmp_path / "recovered.mcap"
    recovered = run_cli("recover", BEFORE_THE_PLUMBING_REFACTOR, "--out", out, timeout=120)
    assert recovered.returncode == 0, recovered.stderr
    assert read(out)[0].tobytes() == recorded.tobytes()


#: The CLI of a later version whose record has one field more, at its end: this one's, patched
#: before anything reads the record.
LATER = """
import sys
from omni_server.servo import record as R
from omni_server.words import Layout, f8
R.TICK = Layout("T", *R.TICK.fields, f8("dummy", "a field of a later version", unit="m"))
R.T, R.TICK_DTYPE, R.WORDS = R.TICK.at, R.TICK.dtype, R.TICK.size
R.LE_DTYPE = R.TICK_DTYPE.newbyteorder("<")
from omni_server.cli import main
sys.exit(main(sys.argv[1:]))
"""


def later_cli(*args, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LATER, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_a_later_version_with_a_field_more_reads_replays_and_resimulates_todays_and_older_recordings(tmp_path):
    today = tmp_path / "today.mcap"
    r = run_cli("run", "--script", "press", "--duration", "1.5", "--record", today, "--set", "zenoh.enabled=false", timeout=300)
    assert r.returncode == 0, r.stderr
    for path, ticks in ((BEFORE_THE_PLUMBING_REFACTOR, 3050), (today, len(read(today)[0]))):
        info = later_cli("info", path)
        assert info.returncode == 0, info.stderr
        d = json.loads(info.stdout)
        assert d["ticks"] == ticks and d["missing_fields"] == ["dummy"], (path, d)
        again = tmp_path / f"again-{path.stem}.mcap"
        resim = later_cli("replay", path, "--resimulate", "--record", again)
        assert resim.returncode == 0, resim.stderr
        assert json.loads(resim.stdout.splitlines()[-1])["bit_exact"] is True, resim.stdout
        # And back: this version reads the later one's file, which holds the field.
        records, *_ = read(again)
        assert len(records) == ticks and np.array_equal(records["force"], read(path)[0]["force"])
    replay = later_cli("replay", today, "--speed", "20", "--set", "zenoh.enabled=false")
    assert replay.returncode == 0, replay.stderr
    # A file of this version lacks no field for this version.
    assert json.loads(run_cli("info", today).stdout)["missing_fields"] == []
