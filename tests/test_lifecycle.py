"""A server's lifecycle: named states, steps undone in reverse order on a failure and on stop, a
failure that names its step and transition; and the device's typed info, which the limits in
force come from."""

import math
import os

import pytest
from hypothesis import given
from hypothesis import strategies as st

from omni_server.config import load_config
from omni_server.device import LIMITS, DeviceInfo
from omni_server.errors import ComponentError, DriverError
from omni_server.lifecycle import Lifecycle, Step
from omni_server.rendering.safety import SP
from omni_server.server import Server
from omni_server.servo import scheduling
from omni_server.servo.loop import CT
from omni_server.servo.params import assemble


def steps(log, names, failing=None, fail_with=RuntimeError("no")):
    """Steps that note their up and down in ``log``; the one named ``failing`` raises in up."""

    def up(name):
        def do():
            log.append(f"up {name}")
            if name == failing:
                raise fail_with

        return do

    return [Step(name, up(name), lambda name=name: log.append(f"down {name}")) for name in names]


def test_a_failing_step_undoes_every_step_done_in_reverse_and_names_itself_and_its_transition():
    log, life = [], Lifecycle()
    life.run("configure", steps(log, ["a", "b"]))
    assert life.state == "inactive"
    with pytest.raises(ComponentError, match=r"^d failed: could not start \(activate\): no$"):
        life.run("activate", steps(log, ["c", "d", "e"], failing="d"))
    assert log == ["up a", "up b", "up c", "up d", "down c", "down b", "down a"]
    assert life.state == "finalized"


def test_an_omni_error_is_raised_as_it_is_and_a_half_done_step_is_undone_when_it_says_so():
    log, life = [], Lifecycle()
    refused = DriverError("HD_INVALID_HANDLE", "no device")
    half = Step("half", lambda: (log.append("up half"), exec("raise refused", {"refused": refused})),
                lambda: log.append("down half"), undo_failed=True)  # fmt: skip
    with pytest.raises(DriverError) as caught:
        life.run("configure", [*steps(log, ["a"]), half])
    assert caught.value is refused
    assert log == ["up a", "up half", "down half", "down a"]


def test_deactivate_then_shutdown_undo_activation_first_and_a_failing_undo_is_a_warning():
    log, life = [], Lifecycle()
    life.run("configure", steps(log, ["a"]))
    broken = Step("b", lambda: log.append("up b"), lambda: exec("raise OSError('stuck')"))
    life.run("activate", [broken, *steps(log, ["c"])])
    assert life.state == "active"
    life.deactivate()
    assert life.state == "inactive" and log[-1] == "down c" and "down a" not in log
    assert life.warnings == ["b did not close cleanly: stuck"]
    life.shutdown()
    life.shutdown()  # again: nothing left to undo
    assert life.state == "finalized" and log.count("down a") == 1
    with pytest.raises(RuntimeError, match="cannot activate a lifecycle that is finalized"):
        life.run("activate", [])


class Refusing:
    """An attachment whose start fails; it notes what was running when it was asked."""

    component = "refusing sink"

    def __init__(self, server):
        self.server, self.seen = server, {}

    def start(self):
        self.seen = {"state": self.server.lifecycle.state, "scene thread": self.server.feed._thread.is_alive(),
                     "affinity": os.sched_getaffinity(0)}  # fmt: skip
        raise OSError("port in use")

    def close(self):
        raise AssertionError("never started, so never closed")


def test_a_server_whose_sink_cannot_start_undoes_what_started_and_names_the_sink_and_transition():
    cpus = os.sched_getaffinity(0)
    server = Server(load_config(None, ["zenoh.enabled=false"]))
    sink = Refusing(server)
    server.add_service(sink)
    closed = []
    server.driver.close = lambda: closed.append("device")
    with pytest.raises(ComponentError, match=r"^refusing sink failed: could not start \(activate\): port in use$"):
        server.start(duration_s=5.0)
    assert sink.seen["state"] == "inactive" and sink.seen["scene thread"], "it starts after the device and the threads"
    if server.servo_cpu is not None:
        assert server.servo_cpu not in sink.seen["affinity"], "configured: the shell keeps off the servo's CPU"
    assert closed == ["device"] and not server.running()
    assert server.lifecycle.state == "finalized" and server.control.i8[CT.ticks] == 0, "the loop never ran"
    assert os.sched_getaffinity(0) == cpus and scheduling.SERVO_CPU == [], "the placement was undone"


def test_stop_goes_through_the_named_states_and_the_device_limits_join_the_configured_ones():
    server = Server(load_config(None, ["zenoh.enabled=false"]))
    server.driver.device_info = lambda: DeviceInfo(max_force=1.5, max_stiffness=300.0, buttons=2, orientation_sensed=True)
    server.start(duration_s=0.2)
    assert server.lifecycle.state == "active"
    assert server.limits.max_force == 1.5 and server.limits.max_stiffness == 300.0, "the device's, lower"
    assert server.limits.max_damping == server.config.device.max_damping, "the configured one, where the device says none"
    assert server.limits.orientation_sensed and server.limits.workspace_radius == server.config.device.device_model.workspace_radius
    assert server.safety[SP.max_force] == 1.5, "the loop is held to them"
    server.wait(10.0)
    summary = server.stop()
    assert server.lifecycle.state == "finalized" and summary["exit"] == "duration reached"


finite = st.floats(min_value=1e-3, max_value=1e4)


@given(device=st.fixed_dictionaries({}, optional={key: finite for key in LIMITS}), configured=st.tuples(*[finite] * 4))
def test_the_limits_in_force_are_each_the_lower_of_the_devices_and_the_configured_ones(device, configured):
    own = DeviceInfo.from_limits(device, buttons=2, actuated_axes=3)
    allowed = DeviceInfo(**dict(zip(LIMITS, configured)), workspace_radius=0.1)
    limits = own.within(allowed)
    for key in LIMITS:
        assert getattr(limits, key) == min(device.get(key, math.inf), getattr(allowed, key))
    assert (limits.buttons, limits.actuated_axes, limits.workspace_radius) == (2, 3, 0.1)
    assert own.limits() == device and own.reports_limits == bool(device)


def test_the_one_assembly_holds_the_loops_words_to_the_limits_in_force():
    config = load_config(None, ["zenoh.enabled=false"])
    params = assemble(config, DeviceInfo(max_force=2.0, max_continuous_force=0.5, max_damping=1.0, max_stiffness=100.0))
    assert params.safety[SP.max_force] == 2.0 and params.safety[SP.max_continuous] == 0.5
    assert params.control.f8[CT.max_damping] == 1.0 and params.material_limits == (100.0, 1.0)
    params.hold_to(DeviceInfo())  # a device that reports nothing: the configuration's alone
    assert params.safety[SP.max_force] == config.device.max_force and params.material_limits == (math.inf, math.inf)
