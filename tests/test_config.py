"""Config loading: the documented default file, overrides, and errors that say where and why."""

import dataclasses
import subprocess
import sys
import typing
import warnings

import pytest

from omni_server import drivers
from omni_server.config import MOVED, Config, ConfigWarning, DriverConfig, load_config
from omni_server.errors import ConfigError, OmniError

from .conftest import ROOT


def write(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_root_config_toml_documents_exactly_the_defaults():
    assert load_config(ROOT / "config.toml") == Config() == load_config(None)


def test_config_is_frozen():
    c = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.device.max_force = 10.0


def test_device_arm_comes_from_config(tmp_path):
    c = load_config(write(tmp_path, "[device]\nL1 = 0.14\nwaist = [-0.5, 0.5]\n"))
    assert c.device.arm.L1 == 0.14 and c.device.arm.waist == (-0.5, 0.5)
    assert c.device.arm.params[0] == 0.14


def test_touch_model_brings_its_own_limits(tmp_path):
    c = load_config(write(tmp_path, '[device]\nmodel = "touch"\n'))
    assert (c.device.max_force, c.device.max_stiffness, c.device.max_damping) == (3.3, 400.0, 4.0)


@pytest.mark.parametrize(
    "text, key, reason",
    [
        ("[device]\nmax_forse = 2.0\n", "device.max_forse", "unknown key"),
        ("[gadgets]\n", "gadgets", "unknown key"),
        ('[device]\nmax_force = "high"\n', "device.max_force", "must be a number"),
        ("[device]\nmax_force = true\n", "device.max_force", "must be a number"),
        ("[device]\nmax_force = -1.0\n", "device.max_force", "greater than 0"),
        ("[device]\nmax_force = 4.0\n", "device.max_force", "exceeds the PHANTOM Omni's nominal 3.3"),
        ('[device]\nmodel = "touch"\nmax_stiffness = 500.0\n', "device.max_stiffness", "Geomagic Touch's nominal 400"),
        ('[device]\nmodel = "falcon"\n', "device.model", "must be one of"),
        ("[device]\nwaist = [1.0]\n", "device.waist", "list of 2 numbers"),
        ("[device]\nwaist = [1.0, -1.0]\n", "device.waist", "below upper limit"),
        ("[device]\nL1 = nan\n", "device.L1", "finite"),
        ("device = 3\n", "device", "must be a table"),
        ("[driver.sim]\npress_force = 9.0\n", "driver.sim.press_force", "must be at most 3.3"),
        ('[driver.sim]\npress_force = "firm"\n', "driver.sim.press_force", "must be a number"),
        ('[driver.sim]\nscript = "dance"\n', "driver.sim.script", "must be one of 'demo', 'idle', 'press'"),
        ("[driver.openhaptics]\nport = 1\n", "driver.openhaptics.port",
         "unknown key (expected one of: library, device_name, position_tolerance)"),
        ("[driver]\nscrpt = 1\n", "driver.scrpt", "unknown key (expected one of: kind, sim, openhaptics)"),
        ('[driver]\nkind = "replay"\n', "driver.kind", "must be one of 'sim', 'openhaptics', got 'replay'"),
        ("[driver]\nsim = 3\n", "driver.sim", "must be a table"),
        ('[driver]\nscript = "press"\n[driver.sim]\nscript = "idle"\n', "driver.script",
         "set both as driver.script and as driver.sim.script: keep only driver.sim.script"),
    ],
)
def test_bad_values_name_file_key_and_reason(tmp_path, text, key, reason):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert e.value.key == key
    assert str(path) in str(e.value) and key in str(e.value) and reason in str(e.value)


def test_unreadable_files(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[device\n"))


def test_overrides_apply_and_are_checked(tmp_path):
    c = load_config(None, ["device.max_force=2.0", 'device.model="touch"'])
    assert c.device.max_force == 2.0 and c.device.model == "touch"
    # Bare words are read as strings.
    assert load_config(None, ["device.model=touch"]).device.model == "touch"
    with pytest.raises(ConfigError) as e:
        load_config(write(tmp_path, "[device]\n"), ["device.max_force=9"])
    assert e.value.source == "--set" and e.value.key == "device.max_force"
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config(None, ["device.max_force"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(None, ["device.nope=1"])


def test_error_hierarchy():
    assert issubclass(ConfigError, OmniError)


def test_each_driver_has_its_own_section(tmp_path):
    path = write(tmp_path, '[driver]\nkind = "openhaptics"\n[driver.sim]\nscript = "press"\npress_force = 2.0\n'
                           '[driver.openhaptics]\nlibrary = "/opt/libHD.so"\nposition_tolerance = 0.01\n')
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConfigWarning)  # the new layout warns of nothing
        c = load_config(path, ["driver.sim.operator=impaired"])
    assert c.driver.kind == "openhaptics"
    assert (c.driver.sim.script, c.driver.sim.press_force, c.driver.sim.operator) == ("press", 2.0, "impaired")
    assert c.driver.sim.hand_stiffness == 200.0  # the defaults of what the table leaves out
    assert (c.driver.openhaptics.library, c.driver.openhaptics.position_tolerance) == ("/opt/libHD.so", 0.01)
    assert c.driver.openhaptics.device_name == "Default Device"
    # --set reaches into a driver's table, and is checked like the file.
    assert load_config(None, ["driver.sim.script=press"]).driver.sim.script == "press"
    with pytest.raises(ConfigError) as e:
        load_config(None, ["driver.sim.press_force=0"])
    assert (e.value.source, e.value.key) == ("--set", "driver.sim.press_force") and "greater than 0" in e.value.reason


def test_old_flat_driver_keys_still_load_with_one_warning_each(tmp_path, cli):
    # The one test of the layout before [driver.sim] and [driver.openhaptics]: keys straight under
    # [driver], in a file and in --set (twice: still one warning).
    path = write(tmp_path, '[driver]\nscript = "press"\nlibrary = "/opt/libHD.so"\nhand_damping = 1.0\n')
    overrides = ["driver.press_force=2.0", "driver.press_force=2.5", "driver.sim.hand_damping=2.0"]
    with pytest.warns(ConfigWarning) as caught:
        c = load_config(path, overrides)
    assert [str(w.message) for w in caught] == [
        f"{path}: driver.script moved to driver.sim.script (accepted)",
        f"{path}: driver.hand_damping moved to driver.sim.hand_damping (accepted)",
        f"{path}: driver.library moved to driver.openhaptics.library (accepted)",
        "--set: driver.press_force moved to driver.sim.press_force (accepted)",
    ]
    assert (c.driver.sim.script, c.driver.sim.press_force, c.driver.openhaptics.library) == ("press", 2.5, "/opt/libHD.so")
    assert c.driver.sim.hand_damping == 2.0  # --set wins over the file, whichever layout each uses
    # The command line shows each as one line, as its other warnings.
    r = cli("--config", path, *(a for o in overrides for a in ("--set", o)), "workspace", "--out", "", "--grid", "5")
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == [f"omni-server: warning: {w.message}" for w in caught]


def test_a_key_set_both_old_and_new_is_refused():
    with pytest.raises(ConfigError) as e:
        load_config(None, ["driver.library=/a/libHD.so", "driver.openhaptics.library=/b/libHD.so"])
    assert e.value.source == "--set" and e.value.key == "driver.library"
    assert "driver.library" in str(e.value) and "driver.openhaptics.library" in str(e.value)


def test_the_driver_table_gives_the_config_its_sections_and_choices():
    sections = {name: kind for name, kind in typing.get_type_hints(DriverConfig).items() if name != "kind"}
    with_settings = {name: entry.settings for name, entry in drivers.DRIVERS.items() if entry.settings}
    assert sections == with_settings
    assert drivers.names() == ("sim", "openhaptics")
    assert dataclasses.fields(DriverConfig)[0].metadata["choices"] == drivers.names()
    # replay re-simulates recordings: in the table (its kind code), never a user's choice.
    assert drivers.DRIVERS["replay"].kind == 2 and not drivers.DRIVERS["replay"].selectable
    with pytest.raises(ConfigError, match=r"unknown driver 'replay' \(known: sim, openhaptics\)"):
        drivers.driver_class("replay")
    assert drivers.driver_class("sim").__name__ == "SimDriver"
    # Every old key has a place in the new layout.
    c = Config()
    for old, new in MOVED.items():
        _, name, field = new.split(".")
        assert old == f"driver.{field}" and hasattr(getattr(c.driver, name), field), new


def test_loading_the_config_loads_no_driver():
    code = ("import sys; import omni_server.drivers.settings; assert 'numba' not in sys.modules; "
            "import omni_server.config; "
            "print(sorted(m for m in sys.modules if m.startswith('omni_server.drivers')))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['omni_server.drivers', 'omni_server.drivers.base', 'omni_server.drivers.settings']"


def test_the_cli_driver_choices_are_the_table_names(cli):
    from omni_server.cli import build_parser

    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    option = {name: next(a for a in commands[name]._actions if a.dest == "driver") for name in ("run", "bench")}
    assert tuple(option["bench"].choices) == drivers.names()
    assert "sim or openhaptics" in option["run"].help
    r = cli("run", "--driver", "nosuch", "--duration", "1", "--set", "zenoh.enabled=false")
    assert r.returncode == 3 and "driver.kind: must be one of 'sim', 'openhaptics', got 'nosuch'" in r.stderr, r.stderr
    r = cli("bench", "servo", "--driver", "nosuch")
    assert r.returncode == 2 and "choose from 'sim', 'openhaptics'" in r.stderr, r.stderr
