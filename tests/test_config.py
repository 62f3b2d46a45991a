"""Config loading: the documented default file, overrides, and errors that say where and why."""

import dataclasses

import pytest

from omni_server.config import Config, load_config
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
        ("[devices]\n", "devices", "unknown key"),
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
