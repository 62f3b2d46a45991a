"""The command line under bad input (issue 22): the global options before and after the command
merged, and everything else refused in one line with a documented exit code, never a traceback
nor a wait for good. Every case runs the real ``omni-server`` as a subprocess."""

import json
import os

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory

from omni_server.errors import ConfigError, SceneError, UsageError
from omni_server.recording import ticks
from omni_server.recording.reader import RecordingError, read
from omni_server.servo.record import TICK_DTYPE

from .conftest import run_cli, run_cli_all
from .test_zenoh import endpoint, free_port

#: Long enough for a cold numba cache on a loaded machine; a command that waits for good fails.
TIMEOUT = 300


def one_line(r, code: int) -> str:
    """The one line a refusal with ``code`` prints (numba's lines aside, if any), with no traceback."""
    lines = [line for line in r.stderr.splitlines() if line.strip() and "numba" not in line.lower()]
    assert r.returncode == code and "Traceback" not in r.stderr and len(lines) == 1, (r.returncode, r.stderr)
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """What a user may give instead of a recording, a scene or an output; and a real recording."""
    d = tmp_path_factory.mktemp("inputs")
    rec = d / "rec.mcap"
    r = run_cli("run", "--duration", "1", "--record", rec, "--set", "zenoh.enabled=false", timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    (d / "eight.mcap").write_bytes(rec.read_bytes()[:8])
    (d / "empty.mcap").write_bytes(b"")
    (d / "folder").mkdir()
    os.mkfifo(d / "fifo")
    os.mkfifo(d / "fifo.png")
    (d / "latin1.toml").write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    return {"rec": rec, "eight": d / "eight.mcap", "empty": d / "empty.mcap", "folder": d / "folder", "fifo": d / "fifo",
            "fifo.png": d / "fifo.png", "latin1": d / "latin1.toml", "missing": d / "missing.mcap", "dir": d}  # fmt: skip


def copy_recording(src, dst, metadata=lambda name, data: data, tick_schema=None, tick_body=None) -> None:
    """``src`` rewritten to ``dst`` with the mcap writer: each metadata record as ``metadata(name,
    data)`` makes it (None: left out), the tick channel's definition and message bodies (after the
    CDR header) as ``tick_schema`` and ``tick_body`` make them."""
    schemas, channels, tick_schema_id, tick_channel = {0: 0}, {}, None, None
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g)
        for r in StreamReader(f).records:
            if isinstance(r, Header):
                w.start(r.profile, r.library)
            elif isinstance(r, Schema):
                data = r.data
                if r.name == ticks.SCHEMA_NAME:
                    tick_schema_id, data = r.id, tick_schema(data) if tick_schema else data
                schemas[r.id] = w.register_schema(r.name, r.encoding, data)
            elif isinstance(r, Channel):
                channels[r.id] = w.register_channel(r.topic, r.message_encoding, schemas[r.schema_id], r.metadata)
                tick_channel = r.id if r.schema_id == tick_schema_id else tick_channel
            elif isinstance(r, Message):
                data = r.data
                if r.channel_id == tick_channel and tick_body:
                    data = data[:4] + tick_body(data[4:])
                w.add_message(channels[r.channel_id], r.log_time, data, r.publish_time, r.sequence)
            elif isinstance(r, Metadata) and (edited := metadata(r.name, dict(r.metadata))) is not None:
                w.add_metadata(r.name, edited)
        w.finish()


# --- 1. --set and --config before and after the command ------------------------------------------


def test_a_set_before_the_command_holds_when_another_follows_it(tmp_path):
    # A lowered force limit before the command held nothing once a --set followed it: 2.04 N recorded.
    rec = tmp_path / "a.mcap"
    r = run_cli("--set", "device.max_force=0.5", "--set", "driver.sim.press_force=1.0", "run", "--script", "press",
                "--set", "driver.sim.press_force=2.0", "--record", rec, "--duration", "3", "--set", "zenoh.enabled=false",
                timeout=TIMEOUT)  # fmt: skip
    assert r.returncode == 0, r.stderr
    records, _, metadata = read(rec)
    config = json.loads(metadata["config"]["json"])
    assert config["device"]["max_force"] == 0.5
    assert config["driver"]["sim"]["press_force"] == 2.0  # in command-line order: the later wins
    assert 0.45 < np.linalg.norm(records["force"], axis=1).max() <= 0.5
    # An unsafe limit before the command was dropped too, and the run went ahead with the default.
    line = one_line(run_cli("--set", "device.max_force=100", "run", "--set", "zenoh.enabled=false", "--duration", "1"),
                    ConfigError.exit_code)  # fmt: skip
    assert "device.max_force" in line and "100" in line


def test_of_two_configs_the_later_is_read_and_every_set_applies(cli, tmp_path):
    for name, l2 in (("a.toml", 0.13), ("b.toml", 0.14)):
        (tmp_path / name).write_text(f"[device]\nL2 = {l2}\n")
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"

    def summary(*args):
        r = cli(*args, "--out", "", "--grid", "9", "--json")
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout.splitlines()[-1])

    both = summary("--config", a, "--set", "device.L1=0.2", "workspace", "--config", b, "--set", "zenoh.enabled=false")
    assert both == summary("workspace", "--config", b, "--set", "device.L1=0.2")
    assert both != summary("workspace", "--config", b) and both != summary("workspace", "--config", a, "--set", "device.L1=0.2")


# --- 2. bad input: one line, a documented code ---------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "1e308", "-1", "0"])
def test_run_takes_a_positive_finite_bounded_duration(value):
    # nan, inf and 1e308 were tracebacks, -1 ran for good, 0 ran nothing.
    line = one_line(run_cli("run", "--duration", value, "--set", "zenoh.enabled=false", timeout=TIMEOUT), UsageError.exit_code)
    assert "argument --duration: must be a finite number > 0 and <= 1e+07" in line and repr(value) in line


def test_what_is_no_recording_is_refused_in_one_line(files):
    reasons = {"eight": "8 bytes, too few for an MCAP file", "folder": "is not a regular file", "fifo": "is not a regular file",
               "missing": "cannot open: No such file or directory", "empty": "empty file"}  # fmt: skip
    cases = [(name, command) for name in reasons for command in ("info", "replay", "analyze", "recover")]
    outs = {command: ["--out", files["dir"] / f"{name}.{command}"] if command in ("analyze", "recover") else [] for name, command in cases}
    results = run_cli_all([(command, files[name], *outs[command]) for name, command in cases], timeout=TIMEOUT)
    for (name, command), r in zip(cases, results):
        line = one_line(r, RecordingError.exit_code)
        assert line.startswith(f"omni-server: error: {files[name]}: "), (command, line)
        assert reasons[name] in line or (command == "recover" and "nothing readable to recover" in line), (command, line)
    assert not (files["dir"] / "eight.recover").exists()  # a failed recover leaves no empty file


#: Edits of a recording's metadata (record, key, value; None: the key left out) and what a replay says.
EDITS = [
    (("config", "json", "[1"), "metadata config.json is broken: not JSON"),
    (("config", "json", "[" * 100_000 + "]" * 100_000), "metadata config.json is broken: not accepted as JSON: nested more"),
    (("config", "json", "[1, 2]"), "metadata config.json is broken: a JSON list, not an object"),
    (("config", "json", None), "holds no readable config metadata"),
    (("omni_server", "driver", "[1]"), "metadata omni_server.driver is broken: a JSON list, not an object"),
    (("omni_server", "clock_offset_ns", "abc"), "metadata omni_server.clock_offset_ns is broken: not an integer"),
    (("omni_server", "rate_hz", "abc"), "metadata omni_server.rate_hz is broken: not a rate in Hz"),
    (("omni_server", "rate_hz", "nan"), "metadata omni_server.rate_hz is broken: not a rate in Hz"),
]  # fmt: skip


def test_a_replay_of_edited_metadata_says_what_is_wrong(files, tmp_path):
    # Were KeyError, ValueError, RecursionError and AttributeError tracebacks, or a replay of nonsense.
    outs = [tmp_path / f"edited{i}.mcap" for i in range(len(EDITS))]
    for out, ((name, key, value), _) in zip(outs, EDITS):

        def edited(record, data, name=name, key=key, value=value):
            if record == name:
                data.pop(key) if value is None else data.update({key: value})
            return data

        copy_recording(files["rec"], out, metadata=edited)
    results = run_cli_all([("replay", out, "--set", "zenoh.enabled=false") for out in outs], timeout=TIMEOUT)
    for out, (_, reason), r in zip(outs, EDITS, results):
        line = one_line(r, RecordingError.exit_code)
        assert line.startswith(f"omni-server: error: {out}: {reason}"), line


def test_a_replay_without_the_run_metadata_plays(files, tmp_path):
    # The omni_server record is what older tools leave out: a replay plays on without it (was a KeyError).
    out = tmp_path / "bare.mcap"
    copy_recording(files["rec"], out, metadata=lambda name, data: None if name == "omni_server" else data)
    r = run_cli("replay", out, "--speed", "100", "--set", f'zenoh.listen=["{endpoint(free_port())}"]', timeout=TIMEOUT)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1])["published"] == len(read(files["rec"])[0]), r.stderr


def later_version(definition: bytes, kind: str, after: str) -> tuple[bytes, int]:
    """The tick definition with a field ``extra`` of ``kind`` after the field ``after``, and where
    the field's bytes go in a message body."""
    lines = definition.decode().splitlines()
    at = next(i for i, line in enumerate(lines) if line.split()[1:2] == [after])
    lines.insert(at + 1, f"{kind} extra  # a field of a later version")
    return ("\n".join(lines) + "\n").encode(), TICK_DTYPE.fields[after][1] + TICK_DTYPE.fields[after][0].itemsize


def test_a_later_versions_recording_with_one_tick_field_more_reads(files, tmp_path):
    # Was an IndexError: no tick message had this version's length, so none was read.
    recorded = read(files["rec"])[0]
    for kind, after, value in (("float64", "flags", b"\x00" * 7 + b"\x40"), ("uint8", "t_ns", b"\x07" + b"\x00" * 7)):
        out = tmp_path / f"later_{kind}.mcap"
        definition, offset = later_version(ticks.schema(), kind, after)
        # After a uint8, CDR pads to the next float64's 8-byte boundary: 7 bytes.
        copy_recording(files["rec"], out, tick_schema=lambda _: definition,
                       tick_body=lambda body: body[:offset] + value + body[offset:])  # fmt: skip
        r = run_cli("info", out, timeout=TIMEOUT)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["ticks"] == len(recorded)
        assert read(out)[0].tobytes() == recorded.tobytes()
        with open(out, "rb") as f:  # a ROS 2 decoder, from the definition alone, agrees on every field
            decoded = make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/omni0/ticks"])
            first = next(decoded)[3]
        assert first.extra == np.frombuffer(value[: 8 if kind == "float64" else 1], kind)[0]
        assert first.tick == recorded["tick"][0]
        assert list(first.q) == list(recorded["q"][0]) and list(first.force) == list(recorded["force"][0])
    # A field of no fixed size is named, in one line.
    out = tmp_path / "later_string.mcap"
    copy_recording(files["rec"], out, tick_schema=lambda data: later_version(data, "string", "flags")[0])
    line = one_line(run_cli("info", out), RecordingError.exit_code)
    assert line == (f"omni-server: error: {out}: its omni_server/msg/Tick definition is not one this version reads: "
                    "field 'extra' is of type 'string', not a number or fixed array of numbers")  # fmt: skip


@pytest.mark.parametrize("speed", ["0", "-1", "nan", "inf"])
def test_replay_takes_a_positive_finite_speed(files, speed):
    # 0 played at speed 1.
    line = one_line(run_cli("replay", files["rec"], "--speed", speed), UsageError.exit_code)
    assert "argument --speed: must be a finite number > 0" in line


def test_echo_with_no_server_there_says_so():
    # Exited 0, having printed nothing.
    line = one_line(run_cli("echo", "--connect", "tcp/127.0.0.1:1", "--duration", "30"), ConfigError.exit_code)
    assert line == "omni-server: error: zenoh: --connect: no server is alive at tcp/127.0.0.1:1 (none answered within 5 s)"


def test_load_scene_reads_the_file_first_and_names_the_byte_that_is_not_utf8(files):
    # Was a UnicodeDecodeError traceback, after a session had been opened.
    line = one_line(run_cli("load-scene", files["latin1"], "--connect", "tcp/127.0.0.1:1"), SceneError.exit_code)
    assert line.startswith(f"omni-server: error: {files['latin1']}: scene file is not UTF-8") and "byte 11" in line, line


def test_what_is_not_a_regular_file_is_refused_at_once(files):
    # Each of these waited for good on the FIFO, or was a traceback (a folder, a missing one, /proc).
    fifo, folder, rec = files["fifo"], files["folder"], files["rec"]
    run = ("run", "--duration", "1", "--set", "zenoh.enabled=false")
    cases = [
        ((*run, "--record", fifo), f"--record {fifo}: is a folder, FIFO or socket"),
        ((*run, "--record", folder), f"--record {folder}: is a folder, FIFO or socket"),
        (("recover", rec, "--out", fifo), f"--out {fifo}: is a folder, FIFO or socket"),
        (("recover", rec, "--out", folder), f"--out {folder}: is a folder, FIFO or socket"),
        (("recover", rec, "--out", folder / "missing" / "x.mcap"), "cannot be written: No such file or directory"),
        (("recover", rec, "--out", "/dev/full"), "--out /dev/full: cannot be written: No space left on device"),
        (("replay", rec, "--resimulate", "--record", fifo), f"--record {fifo}: is a folder, FIFO or socket"),
        (("analyze", rec, "--out", "/proc/x"), "--out /proc/x: cannot be written"),
        (("workspace", "--out", files["fifo.png"], "--grid", "5"), f"--out {files['fifo.png']}: is a folder, FIFO or socket"),
        (("echo", "--zenoh-config", fifo, "--duration", "1"), f"{fifo}: --zenoh-config: is not a regular file"),
    ]  # fmt: skip
    for (args, part), r in zip(cases, run_cli_all([args for args, _ in cases], timeout=TIMEOUT)):
        code = ConfigError.exit_code if "--zenoh-config" in args else UsageError.exit_code
        line = one_line(r, code)
        assert part in line, (args, line)
    line = one_line(run_cli("recover", fifo, timeout=TIMEOUT), RecordingError.exit_code)
    assert line == f"omni-server: error: {fifo}: is not a regular file"


# --- 3. every subcommand's arguments, fuzzed --------------------------------------------------------


def test_fuzzed_arguments_are_one_line_with_a_documented_code(files, tmp_path):
    """Bad numbers, missing files, folders, /dev/null, empty files and huge values for each
    subcommand: never exit 1, never a traceback, one line that names the argument or the file."""
    rec, fifo, folder, missing = files["rec"], files["fifo"], files["folder"], files["missing"]
    nobody = ("--connect", "tcp/127.0.0.1:1")
    usage, config, scene, recording = UsageError.exit_code, ConfigError.exit_code, SceneError.exit_code, RecordingError.exit_code
    table = [
        ((), usage, "COMMAND"),
        (("nosuch",), usage, "nosuch"),
        (("--set",), usage, "--set"),
        (("workspace", "--grid", "0"), usage, "--grid"),
        (("workspace", "--grid", "-1"), usage, "--grid"),
        (("workspace", "--grid", "100000"), usage, "--grid"),
        (("workspace", "--grid", "1e3"), usage, "--grid"),
        (("workspace", "--out", tmp_path / "w.txt"), usage, "w.txt"),
        (("workspace", "--out", "/proc/x.png", "--grid", "5"), usage, "/proc/x.png"),
        (("workspace", "--out", tmp_path / "no" / "w.png", "--grid", "5"), usage, "w.png"),
        (("run", "--duration", "1e400"), usage, "--duration"),
        (("run", "--rate", "nan", "--duration", "1"), config, "servo.rate_hz"),
        (("run", "--rate", "1e308", "--duration", "1"), config, "servo.rate_hz"),
        (("echo", "--rate", "nan", *nobody), usage, "--rate"),
        (("echo", "--rate", "-1", *nobody), usage, "--rate"),
        (("echo", "--count", "0", *nobody), usage, "--count"),
        (("echo", "--duration", "nan", *nobody), usage, "--duration"),
        (("echo", "--zenoh-config", folder), config, str(folder)),
        (("echo", "--zenoh-config", missing), config, str(missing)),
        (("send-force", "nan", "0", "0", *nobody), usage, "fx"),
        (("send-force", "0", "1e999", "0", *nobody), usage, "fy"),
        (("send-force", "0", "0", "0", "--ttl", "0", *nobody), usage, "--ttl"),
        (("send-force", "0", "0", "0", "--ttl", "inf", *nobody), usage, "--ttl"),
        (("load-scene", missing, *nobody), scene, str(missing)),
        (("load-scene", folder, *nobody), scene, str(folder)),
        (("load-scene", fifo, *nobody), scene, str(fifo)),
        (("load-scene", "/dev/zero", *nobody), scene, "/dev/zero"),
        (("info", "/dev/null"), recording, "/dev/null"),
        (("info", "/dev/zero"), recording, "/dev/zero"),
        (("info", "x" * 5000), recording, "x" * 100),
        (("replay", rec, "--from", "nan"), usage, "--from"),
        (("replay", rec, "--to", "inf"), usage, "--to"),
        (("replay", rec, "--from", "5", "--to", "1", "--set", "zenoh.enabled=false"), recording, "--from 5.0 and --to 1.0"),
        (("replay", rec, "--speed", "1e9"), usage, "--speed"),
        (("replay", rec, "--resimulate", "--scene", missing), scene, str(missing)),
        (("replay", rec, "--resimulate", "--record", folder), usage, str(folder)),
        (("recover", rec, "--out", rec), recording, str(rec)),
        (("recover", rec, "--out", "/dev/full"), usage, "/dev/full"),
        (("analyze", rec, "--out", rec), usage, str(rec)),
        (("analyze", "/dev/null"), recording, "/dev/null"),
        (("bench", "nosuch"), usage, "nosuch"),
        (("bench", "soak", "--seconds", "nan"), usage, "--seconds"),
        (("bench", "soak", "--seconds", "-1"), usage, "--seconds"),
    ]  # fmt: skip
    failures = []
    for (args, code, named), r in zip(table, run_cli_all([args for args, _, _ in table], timeout=TIMEOUT)):
        lines = [line for line in r.stderr.splitlines() if line.strip() and "numba" not in line.lower()]
        if r.returncode != code or r.returncode == 1 or "Traceback" in r.stderr or len(lines) != 1 or named not in lines[0]:
            failures.append((args, r.returncode, r.stderr[-500:]))
    assert not failures, failures
