"""docs/new-driver.md holds true: every driver in the table has its kind, its kernels with the one
shape, and one branch in each dispatch function."""

import inspect
import re

from omni_server import drivers
from omni_server.drivers import base, dispatch

from .conftest import ROOT

GUIDE = (ROOT / "docs" / "new-driver.md").read_text()


def kind_names():
    return {value: name for name, value in vars(base).items() if name.startswith("KIND_")}


def test_every_driver_in_the_table_has_a_branch_in_each_dispatch_function():
    names = kind_names()
    read, write = inspect.getsource(dispatch.driver_read.py_func), inspect.getsource(dispatch.driver_write.py_func)
    assert len(drivers.DRIVERS) >= 3
    for name, entry in drivers.DRIVERS.items():
        kind = names[entry.kind]
        assert re.search(rf"io\.kind == {kind}:\n\s+return {name}_read\(", read), name
        assert re.search(rf"io\.kind == {kind}:\n\s+{name}_write\(", write), name


def test_every_driver_kernel_has_the_one_shape():
    for name, entry in drivers.DRIVERS.items():
        module = entry.target.split(":")[0]
        kernels = module if name != "openhaptics" else module + "_kernels"
        mod = __import__(kernels, fromlist=["_"])
        read, write = getattr(mod, f"{name}_read"), getattr(mod, f"{name}_write")
        assert list(inspect.signature(read.py_func).parameters) == ["state", "params", "table", "tick", "q_out", "pose_out"], name
        assert list(inspect.signature(write.py_func).parameters) == ["state", "params", "table", "tau", "dt"], name
        assert entry.load().kind == entry.kind


def test_the_kind_codes_are_distinct_and_the_guide_names_every_place():
    codes = [entry.kind for entry in drivers.DRIVERS.values()]
    assert len(set(codes)) == len(codes)
    for place in ("drivers/settings.py", "drivers/__init__.py", "drivers/base.py", "drivers/dispatch.py", "device.py", "config.py"):
        assert place in GUIDE, place
        assert (ROOT / "omni_server" / place).exists(), place


def test_a_models_arm_is_the_default_of_the_device_table():
    # The guide says a new model's arm reaches every kernel; [device] had the Omni's defaults whatever the model.
    from dataclasses import replace

    from omni_server.config import load_config
    from omni_server.device import MODELS
    from omni_server.kinematics import Arm

    touch = MODELS["touch"]
    MODELS["touch"] = replace(touch, arm=Arm(0.2, 0.15, -0.01, 0.02, (-1.0, 1.0), (0.0, 1.5), (-1.0, 0.5)))
    try:
        assert load_config(None, ['device.model="touch"']).device.arm == MODELS["touch"].arm
        assert load_config(None, ['device.model="touch"', "device.L1=0.21"]).device.arm.L1 == 0.21, "a field given wins"
    finally:
        MODELS["touch"] = touch
