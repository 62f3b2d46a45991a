"""docs/new-sink.md holds true: a sink is one module and one row in ``sinks.SINKS``, and the table
alone decides which sinks ``run`` and ``replay`` make, how each is fed and what it reports."""

import argparse
import dataclasses
import importlib
import json
import subprocess
import sys
import typing

import pytest

from omni_server import cli, sinks
from omni_server.config import Config, load_config
from omni_server.errors import UsageError

from .conftest import ROOT

GUIDE = (ROOT / "docs" / "new-sink.md").read_text()
RECORDING = ROOT / "tests" / "data" / "recorded_before_the_plumbing_refactor.mcap"

#: The guide's sink: one module. It keeps the tick indices it is handed and writes them out once closed.
PROBE = '''
import json


class TickProbe:
    component = "tick probe"

    def __init__(self, host, path):
        self.path, self.ticks, self.started = path, [], False

    def start(self):
        self.started = True

    def __call__(self, batch):
        self.ticks.extend(batch["tick"].tolist())

    def close(self):
        with open(self.path, "w") as f:
            json.dump({"started": self.started, "ticks": self.ticks}, f)
'''

#: Its one row, added to the table as the guide adds it, by the real CLI's entry point.
LAUNCHER = """import os
import sys

from omni_server import cli, sinks

ROW = sinks.Entry(
    "tick_probe:TickProbe", frozenset(sinks.COMMANDS), enabled=lambda config, args: True,
    arguments=lambda config, args: {"path": os.environ["TICK_PROBE_OUT"]}, report=lambda probe: {"ticks": len(probe.ticks)},
)

if __name__ == "__main__":
    sinks.SINKS["probe"] = ROW
    sys.exit(cli.main())
"""


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """The probe's module and launcher in a folder of their own; returns where it writes its ticks."""
    (tmp_path / "tick_probe.py").write_text(PROBE)
    (tmp_path / "probe_launcher.py").write_text(LAUNCHER)
    out = tmp_path / "ticks.json"
    monkeypatch.setenv("TICK_PROBE_OUT", str(out))
    return out


def ticks_got(out) -> list[int]:
    """The tick indices the probe was handed, as it wrote them once closed."""
    seen = json.loads(out.read_text())
    assert seen["started"]
    return seen["ticks"]


def test_a_new_sink_gets_every_tick_of_a_run_and_is_closed(probe):
    launcher = probe.parent / "probe_launcher.py"
    r = subprocess.run([sys.executable, launcher, "run", "--duration", "1", "--set", "zenoh.enabled=false"],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.split("loop stats: ", 1)[1])
    ticks = ticks_got(probe)
    assert ticks == list(range(len(ticks))) and len(ticks) == summary["ticks"] > 0  # from the first tick, none missed
    assert summary["probe"] == {"ticks": len(ticks)} and summary["dropped_by"] == {"tick probe": 0}


def test_a_replay_feeds_the_same_row_every_played_tick(probe, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(probe.parent))
    # The probe alone: a replay with neither zenoh nor foxglove enabled would publish over zenoh.
    monkeypatch.setattr(sinks, "SINKS", {"probe": importlib.import_module("probe_launcher").ROW})
    assert cli.main(["replay", str(RECORDING), "--speed", "1000"]) == 0
    result = json.loads(capsys.readouterr().out)
    ticks = ticks_got(probe)
    assert ticks == list(range(len(ticks))) and result["published"] == len(ticks) > 0
    assert result["probe"] == {"ticks": len(ticks)}


def every_sink_enabled(*overrides) -> Config:
    return load_config(None, ["zenoh.enabled=true", "foxglove.enabled=true", "ros2.enabled=true", *overrides])


#: A remote teleoperation side, whose server runs the link's sink too.
REMOTE = ('teleop.role="slave"', 'teleop.peer="master"', 'teleop.connect=["tcp/127.0.0.1:7460"]')


def names(config: Config, command: str, record=None) -> list[str]:
    return [name for name, _ in sinks.chosen(config, argparse.Namespace(command=command, record=record))]


def test_the_table_gives_the_config_its_sections_and_each_command_its_rows():
    hints = typing.get_type_hints(Config)
    for name, entry in sinks.SINKS.items():
        assert entry.settings is None or hints[name] is entry.settings, name
        assert callable(entry.load()), entry.target
        assert "replay" not in entry.commands or entry.attach == sinks.FEEDER, name  # a replay has no ring
    for command in sinks.COMMANDS:
        serving = [name for name, entry in sinks.SINKS.items() if command in entry.commands]
        assert names(every_sink_enabled(*REMOTE), command, record="") == serving
    assert names(load_config(None), "run") == ["zenoh"]
    assert names(load_config(None, ["zenoh.enabled=false"]), "run", record="") == ["recording"]
    # A replay shown nowhere publishes over zenoh, whatever [zenoh] says; shown in Foxglove, only if told to.
    assert names(load_config(None, ["zenoh.enabled=false"]), "replay") == ["zenoh"]
    assert names(every_sink_enabled("zenoh.enabled=false"), "replay") == ["foxglove", "ros2"]
    assert names(load_config(None, ["zenoh.enabled=false", "ros2.enabled=true"]), "replay") == ["ros2"]
    with pytest.raises(ValueError, match="no ring"):
        dataclasses.replace(sinks.SINKS["recording"], commands=frozenset(sinks.COMMANDS))


class Made:
    """Stands in for every factory: a sink holding what it was made with."""

    port, ticks, owns_server, ticks_by_device = 8800, 0, True, {}

    def __init__(self, host, **arguments):
        self.host = host
        vars(self).update(arguments)


class Attachments:
    """Stands in for a server: what was handed to it, in order."""

    def __init__(self):
        self.handed = []

    def attach(self, sink, interval_s=None):
        self.handed.append(("fed", sink, interval_s))

    def add_service(self, sink):
        self.handed.append(("service", sink, None))


def test_a_run_makes_feeds_and_reports_its_sinks_as_the_table_says(tmp_path, monkeypatch, capsys):
    fake = {name: dataclasses.replace(entry, target=f"{__name__}:Made") for name, entry in sinks.SINKS.items()}
    monkeypatch.setattr(sinks, "SINKS", fake)
    config = every_sink_enabled("foxglove.display_hz=50")
    with pytest.raises(UsageError, match="--record"):  # refused before any host is made
        cli._Sinks(config, argparse.Namespace(command="run", record=str(tmp_path)))
    chosen = cli._Sinks(config, argparse.Namespace(command="run", record=str(tmp_path / "r.mcap")))
    to = Attachments()
    chosen.attach("server", to=to)
    assert [(how, interval) for how, _, interval in to.handed] == [("fed", None), ("fed", 1 / 50), ("fed", None), ("service", None)]
    zenoh, view, ros2, recorder = (sink for _, sink, _ in to.handed)
    # Beside a ROS 2 node, the server's own session joins the router it would have listened on.
    assert zenoh.host == "server" and zenoh.zc == sinks.beside_ros2(config) and zenoh.zc.listen == () and zenoh.replay is False
    assert view.fc == config.foxglove and ros2.rc == config.ros2 and ros2.replay is False
    assert recorder.path == tmp_path / "r.mcap"
    assert capsys.readouterr().out == "foxglove view on ws://127.0.0.1:8800\n"
    assert chosen.report() == {"recording": {"path": str(tmp_path / "r.mcap"), "ticks": 0, "bytes": 0}}


def test_the_guide_names_every_place():
    for place in ("omni_server/sinks.py", "omni_server/config.py", "servo/edge.py", "server.py", "cli.py"):
        assert place in GUIDE, place
    for word in ("FEEDER", "SERVICE", "component", "error", "critical", "start()", "close()"):
        assert f"`{word}" in GUIDE, word
