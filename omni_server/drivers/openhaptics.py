"""The real device through OpenHaptics' HDAPI (libHD), bound with ctypes: no compile step.

The HD scheduler owns the clock: each of its ticks calls ``servo_callback``, a numba ``cfunc``
that needs no GIL. It opens an HD frame, reads the joint and gimbal angles, the buttons, the
position and the transform, calls the loop's tick (``servo/scheduled.py scheduled_tick``, the
same ``loop_tick`` as the simulated device's loop) through its address, writes
HD_CURRENT_JOINT_TORQUE and closes the frame. It reaches the HD functions, this driver's state
and the loop's tick through a table of addresses (its user data), so it is compiled once and
cached, and this module never imports the servo. hdGetError
returns a 12-byte struct, which the x86-64 and AArch64 C ABIs return in two registers, the first
holding the error code and the internal code: the callback declares it as returning uint64.

Lifecycle: open() hdInitDevice, calibration check, nominal limits, hdEnable(HD_FORCE_OUTPUT);
run_scheduled() hdScheduleAsynchronous + hdStartScheduler, then waits for the loop to finish (the
force ramped out); close() hdStopScheduler, hdUnschedule, hdDisableDevice. Angle mapping and
units: ``openhaptics_kernels.py``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
from pathlib import Path

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic

from .. import faults
from ..device import DeviceInfo
from ..errors import DriverError
from . import openhaptics_kernels as K
from .base import KIND_OPENHAPTICS, Driver

# hdDefines.h / hdScheduler.h (OpenHaptics 3.x)
HD_SUCCESS = 0x0000
HD_INVALID_HANDLE = 0xFFFFFFFF
HD_CALLBACK_DONE, HD_CALLBACK_CONTINUE = 0, 1
HD_FORCE_OUTPUT = 0x4000
HD_CURRENT_BUTTONS = 0x2000
HD_CURRENT_POSITION = 0x2050
HD_CURRENT_TRANSFORM = 0x2052
HD_CURRENT_JOINT_ANGLES = 0x2100
HD_CURRENT_GIMBAL_ANGLES = 0x2150
HD_DEVICE_MODEL_TYPE = 0x2501
HD_DEVICE_SERIAL_NUMBER = 0x2504
HD_UPDATE_RATE = 0x2600
HD_NOMINAL_MAX_STIFFNESS = 0x2602  # N/mm
HD_NOMINAL_MAX_FORCE = 0x2603  # N
HD_NOMINAL_MAX_CONTINUOUS_FORCE = 0x2604  # N
HD_NOMINAL_MAX_DAMPING = 0x2609  # N s/mm
HD_CURRENT_JOINT_TORQUE = 0x2703  # mN m
HD_CALIBRATION_OK = 0x5000
HD_CALIBRATION_NEEDS_UPDATE = 0x5001
HD_CALIBRATION_NEEDS_MANUAL_INPUT = 0x5002
HD_MAX_SCHEDULER_PRIORITY = 0xFFFF

#: HD error code -> (name, what to do about it).
ERRORS = {
    0x0100: ("HD_INVALID_ENUM", "a parameter this device does not support; report it as a bug"),
    0x0101: ("HD_INVALID_VALUE", "a value out of range was sent to the device; report it as a bug"),
    0x0102: ("HD_INVALID_OPERATION", "a call out of order (e.g. outside a frame); report it as a bug"),
    0x0103: ("HD_INVALID_INPUT_TYPE", "a call with the wrong value type; report it as a bug"),
    0x0104: ("HD_BAD_HANDLE", "the device handle is not valid: is another program using the device?"),
    0x0200: ("HD_WARM_MOTORS", "the motors are hot: let the device rest a few minutes"),
    0x0201: ("HD_EXCEEDED_MAX_FORCE", "the force asked for exceeded the device's limit; lower device.max_force"),
    0x0202: ("HD_EXCEEDED_MAX_FORCE_IMPULSE", "the force changed too fast; lower the stiffness or enable servo.passivity"),
    0x0203: ("HD_EXCEEDED_MAX_VELOCITY", "the stylus moved too fast; hold it more gently"),
    0x0204: ("HD_FORCE_ERROR", "the device could not render the force"),
    0x0300: ("HD_DEVICE_FAULT", "the device reported a fault: power-cycle it and run Touch_Diagnostic"),
    0x0301: ("HD_DEVICE_ALREADY_INITIATED", "the device is already open, in this or another program"),
    0x0302: ("HD_COMM_ERROR", "communication with the device was lost: check the USB cable and power"),
    0x0303: ("HD_COMM_CONFIG_ERROR", "the device's port is misconfigured: run Touch_Setup"),
    0x0304: ("HD_TIMER_ERROR", "the servo timer failed: the machine is too loaded"),
    0x0400: ("HD_ILLEGAL_BEGIN", "a frame was begun twice; report it as a bug"),
    0x0401: ("HD_ILLEGAL_END", "a frame was ended without a beginning; report it as a bug"),
    0x0402: ("HD_FRAME_ERROR", "the HD frame failed"),
    0x0500: ("HD_INVALID_PRIORITY", "the scheduler priority is invalid; report it as a bug"),
    0x0501: ("HD_SCHEDULER_FULL", "too many scheduler callbacks: is another program using the device?"),
    0x0600: ("HD_INVALID_LICENSE", "OpenHaptics' license is missing or invalid"),
}


def error_name(code: int) -> tuple[str, str]:
    return ERRORS.get(code, (f"HD error 0x{code:04x}", "see the OpenHaptics reference"))


class HDErrorInfo(ctypes.Structure):
    _fields_ = [("errorCode", ctypes.c_uint), ("internalErrorCode", ctypes.c_int), ("hHD", ctypes.c_uint)]


CALLBACK = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)

#: Where OpenHaptics puts libHD: the SDK's own variable, then the installers' choices.
SEARCH = ("$OH_SDK_BASE/lib/libHD.so", "/usr/lib/libHD.so", "/usr/lib64/libHD.so", "/usr/lib/x86_64-linux-gnu/libHD.so",
          "/opt/OpenHaptics/Developer/3.4-0/lib/libHD.so", "/usr/lib64/libHD.so.3.0.0")  # fmt: skip

_SIGNATURES = {
    "hdInitDevice": (ctypes.c_uint, [ctypes.c_char_p]),
    "hdDisableDevice": (None, [ctypes.c_uint]),
    "hdMakeCurrentDevice": (None, [ctypes.c_uint]),
    "hdEnable": (None, [ctypes.c_uint]),
    "hdDisable": (None, [ctypes.c_uint]),
    "hdStartScheduler": (None, []),
    "hdStopScheduler": (None, []),
    "hdSetSchedulerRate": (None, [ctypes.c_ulong]),
    "hdScheduleAsynchronous": (ctypes.c_ulong, [CALLBACK, ctypes.c_void_p, ctypes.c_ushort]),
    "hdUnschedule": (None, [ctypes.c_ulong]),
    "hdBeginFrame": (None, [ctypes.c_uint]),
    "hdEndFrame": (None, [ctypes.c_uint]),
    "hdGetDoublev": (None, [ctypes.c_uint, ctypes.POINTER(ctypes.c_double)]),
    "hdGetIntegerv": (None, [ctypes.c_uint, ctypes.POINTER(ctypes.c_int)]),
    "hdSetDoublev": (None, [ctypes.c_uint, ctypes.POINTER(ctypes.c_double)]),
    "hdGetString": (ctypes.c_char_p, [ctypes.c_uint]),
    "hdGetError": (HDErrorInfo, []),
    "hdCheckCalibration": (ctypes.c_uint, []),
}


def find_library(configured: str = "") -> str:
    """The libHD to load: ``[driver.openhaptics] library`` if set, else the first of SEARCH that exists."""
    if configured:
        if not Path(configured).exists():
            raise DriverError("HD_LIBRARY_MISSING", f"driver.openhaptics.library = {configured!r} does not exist",
                              "point [driver.openhaptics] library at libHD.so from the OpenHaptics SDK")  # fmt: skip
        return configured
    tried = [os.path.expandvars(p) for p in SEARCH]
    found = ctypes.util.find_library("HD")
    for path in [*tried, *([found] if found else [])]:
        if "$" not in path and Path(path).exists():
            return path
    raise DriverError("HD_LIBRARY_MISSING", f"libHD.so (OpenHaptics HDAPI) not found; looked in {', '.join(tried)}",
                      "install OpenHaptics and the Touch device driver (see the README, 'Running on a real device'), "
                      "or set [driver.openhaptics] library = \"/path/to/libHD.so\"")  # fmt: skip


class HD:
    """libHD, with its prototypes declared; Python-side calls raise DriverError on any HD error."""

    def __init__(self, path: str):
        try:
            self.lib = ctypes.CDLL(path)
        except OSError as e:
            raise DriverError("HD_LIBRARY_MISSING", f"cannot load {path}: {e}", "is it the 64-bit libHD.so of OpenHaptics?") from None
        for name, (restype, argtypes) in _SIGNATURES.items():
            try:
                fn = getattr(self.lib, name)
            except AttributeError:
                raise DriverError("HD_LIBRARY_MISSING", f"{path} has no {name}: not libHD", "set [driver.openhaptics] library to libHD.so") from None
            fn.restype, fn.argtypes = restype, argtypes
        self.path = path

    def __getattr__(self, name):
        return getattr(self.lib, name)

    def address(self, name: str) -> int:
        return ctypes.cast(getattr(self.lib, name), ctypes.c_void_p).value

    def check(self, doing: str) -> None:
        """Raise the first error on HD's error stack, if any."""
        info = self.lib.hdGetError()
        if info.errorCode != HD_SUCCESS:
            name, hint = error_name(info.errorCode)
            while self.lib.hdGetError().errorCode != HD_SUCCESS:
                pass  # empty the stack: the first error is the cause
            raise DriverError(name, f"{doing} failed (internal code {info.internalErrorCode})", hint)

    def get(self, pname: int, n: int = 1) -> np.ndarray:
        out = np.zeros(n)
        self.lib.hdGetDoublev(pname, out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
        return out


# -- the callback --------------------------------------------------------------------------------


@intrinsic
def _pointer(typingctx, address):
    """An int64 address as a void pointer (for carray and the HD calls)."""

    def codegen(context, builder, sig, args):
        return builder.inttoptr(args[0], ir.IntType(8).as_pointer())

    return types.voidptr(types.int64), codegen


@intrinsic
def _call_uint(typingctx, fn, a):
    """void fn(unsigned int a), fn an int64 address: hdBeginFrame, hdEndFrame."""

    def codegen(context, builder, sig, args):
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(32)])
        builder.call(builder.inttoptr(args[0], fnty.as_pointer()), [builder.trunc(args[1], ir.IntType(32))])
        return context.get_dummy_value()

    return types.void(types.int64, types.int64), codegen


@intrinsic
def _call_uint_ptr(typingctx, fn, a, ptr):
    """void fn(unsigned int a, void *ptr): hdGetDoublev, hdGetIntegerv, hdSetDoublev."""

    def codegen(context, builder, sig, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ir.IntType(32), i8p])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        builder.call(f, [builder.trunc(args[1], ir.IntType(32)), builder.inttoptr(args[2], i8p)])
        return context.get_dummy_value()

    return types.void(types.int64, types.int64, types.int64), codegen


@intrinsic
def _call_error(typingctx, fn):
    """hdGetError's first eight bytes (errorCode, internalErrorCode), from its return register."""

    def codegen(context, builder, sig, args):
        fnty = ir.FunctionType(ir.IntType(64), [])
        return builder.call(builder.inttoptr(args[0], fnty.as_pointer()), [])

    return types.int64(types.int64), codegen


# The user-data table: HD function addresses and the loop's tick (servo/scheduled.py), then each
# device's handle, this driver's state and buttons buffer, the tick's own table and the device's
# fault group. One callback serves every device, each in its own frame, as OpenHaptics runs
# several devices.
F_BEGIN, F_END, F_GET_DOUBLES, F_GET_INTS, F_SET_DOUBLES, F_ERROR, F_MAKE_CURRENT, T_TICK, T_DEVICES = range(9)
D_HANDLE, D_STATE, D_BUTTONS, D_TICK_USER, D_GROUP = range(5)
T_FIRST = 9  # the first device's entry
DEVICE = 5  # words per device
MAX_DEVICES = 8
N_TABLE = T_FIRST + DEVICE * MAX_DEVICES
#: What the loop's tick returns (servo/scheduled.py TICK_DONE, TICK_SPREAD): this module never
#: imports the servo.
TICK_DONE, TICK_SPREAD = 1, 2
GROUP = faults.GROUP


@intrinsic
def _call_tick(typingctx, fn, user, stop, imposed):
    """uint32 fn(void *user, int64 stop, int64 imposed), fn an int64 address: the loop's tick."""

    def codegen(context, builder, sig, args):
        i8p = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.IntType(32), [i8p, ir.IntType(64), ir.IntType(64)])
        f = builder.inttoptr(args[0], fnty.as_pointer())
        done = builder.call(f, [builder.inttoptr(args[1], i8p), args[2], args[3]])
        return builder.zext(done, ir.IntType(64))

    return types.int64(types.int64, types.int64, types.int64, types.int64), codegen


@njit(cache=True, nogil=True)
def _take_error(t, dstate, tick):
    """Empty HD's error stack; the first error is this frame's, and the run's if it is the first."""
    first = 0
    while True:
        e = _call_error(t[F_ERROR])
        code = e & 0xFFFFFFFF
        if code == 0:
            break
        if first == 0:
            first = code
            if dstate[K.S.first_error] == 0.0:
                dstate[K.S.first_error], dstate[K.S.first_error_tick] = code, tick
                internal = (e >> 32) & 0xFFFFFFFF
                dstate[K.S.internal_error] = internal - (1 << 32) if internal >= (1 << 31) else internal
    return first


@njit(cache=True, nogil=True)
def _device_frame(t, d, imposed):
    """One device's servo tick inside its own HD frame: ``d`` its entry in the table ``t``;
    ``imposed`` the loop tick's outside faults. Returns the tick's TICK_* bits."""
    dstate = carray(_pointer(t[d + D_STATE]), (K.N_STATE,), np.float64)
    buttons = carray(_pointer(t[d + D_BUTTONS]), (1,), np.int32)
    handle, base = t[d + D_HANDLE], t[d + D_STATE]
    tick = int(dstate[K.S.frames])

    _call_uint(t[F_MAKE_CURRENT], handle)  # the get and set calls below are the current device's
    _call_uint(t[F_BEGIN], handle)
    _call_uint_ptr(t[F_GET_DOUBLES], HD_CURRENT_JOINT_ANGLES, base + 8 * K.S.q)
    _call_uint_ptr(t[F_GET_DOUBLES], HD_CURRENT_GIMBAL_ANGLES, base + 8 * K.S.gimbal)
    _call_uint_ptr(t[F_GET_DOUBLES], HD_CURRENT_POSITION, base + 8 * K.S.position)
    _call_uint_ptr(t[F_GET_DOUBLES], HD_CURRENT_TRANSFORM, base + 8 * K.S.transform)
    _call_uint_ptr(t[F_GET_INTS], HD_CURRENT_BUTTONS, t[d + D_BUTTONS])
    dstate[K.S.buttons] = buttons[0]
    # An error now fails this tick's read: its force is zero; one after the last frame, this one's.
    code = _take_error(t, dstate, tick)
    dstate[K.S.error] = code if code != 0 else dstate[K.S.pending_error]
    dstate[K.S.pending_error] = 0.0
    # An HD error ends the run: zero force now, then a clean stop.
    result = _call_tick(t[T_TICK], t[d + D_TICK_USER], 1 if dstate[K.S.error] != 0.0 else 0, imposed)
    dstate[K.S.frames] += 1.0
    _call_uint_ptr(t[F_SET_DOUBLES], HD_CURRENT_JOINT_TORQUE, base + 8 * K.S.tau)
    _call_uint(t[F_END], handle)
    late = _take_error(t, dstate, tick)
    if late != 0:
        dstate[K.S.pending_error] = late
    return result


@cfunc(types.uint32(types.voidptr), nogil=True, cache=True)
def servo_callback(user):
    """One servo tick of every device, each in its own HD frame, in the table's order (see the
    module docstring). A fault that zeroed a device's force (TICK_SPREAD) zeroes its group's too:
    in the same tick for the devices after it, in the next for those before. Done once every
    device's loop is."""
    t = carray(user, (N_TABLE,), np.int64)
    n = t[T_DEVICES]
    all_done = True
    for i in range(n):
        d = T_FIRST + DEVICE * i
        dstate = carray(_pointer(t[d + D_STATE]), (K.N_STATE,), np.float64)
        if dstate[K.S.done] != 0.0:
            continue
        imposed = 0
        for j in range(n):
            e = T_FIRST + DEVICE * j
            if j != i and t[e + D_GROUP] == t[d + D_GROUP] and carray(_pointer(t[e + D_STATE]), (K.N_STATE,), np.float64)[K.S.spread] != 0.0:
                imposed = GROUP
        result = _device_frame(t, d, imposed)
        dstate[K.S.spread] = 1.0 if result & TICK_SPREAD else 0.0
        if result & TICK_DONE:
            dstate[K.S.done] = 1.0
        else:
            all_done = False
    return HD_CALLBACK_DONE if all_done else HD_CALLBACK_CONTINUE


class OpenHapticsDriver(Driver):
    kind = KIND_OPENHAPTICS
    name = "openhaptics"
    owns_clock = True

    def __init__(self, arm, *, library: str = "", device_name: str = "", position_tolerance: float = 0.005):
        super().__init__()
        self.hd = HD(find_library(library))
        self.device_name, self.handle, self.scheduled = device_name, None, None
        self.state = np.zeros(K.N_STATE)
        self.params = np.concatenate([[position_tolerance], arm.params])
        self.table = np.zeros((1, 1))
        self._device = DeviceInfo(orientation_sensed=True, buttons=2)  # both models; their limits come at open
        self.identity: dict[str, str] = {}
        self._keep: list = []  # what the C side points at must outlive the scheduler

    @classmethod
    def from_config(cls, config, scene) -> "OpenHapticsDriver":
        d = config.driver.openhaptics
        return cls(config.device.arm, library=d.library, device_name=d.device_name, position_tolerance=d.position_tolerance)

    def initial_q(self) -> np.ndarray:
        return self.state[K.S.q : K.S.q + 3].copy()

    def open(self) -> None:
        hd = self.hd
        name = self.device_name.encode() if self.device_name else None  # None: HD_DEFAULT_DEVICE
        handle = hd.hdInitDevice(name)
        if handle == HD_INVALID_HANDLE:
            hd.check(f"hdInitDevice({self.device_name or 'HD_DEFAULT_DEVICE'})")
            raise DriverError("HD_INVALID_HANDLE", f"hdInitDevice({self.device_name!r}) gave no device",
                              "check the device name in Touch_Setup and that the device is connected")  # fmt: skip
        self.handle = handle
        hd.check("hdInitDevice")
        calibration = hd.hdCheckCalibration()
        if calibration != HD_CALIBRATION_OK:
            self._release()
            why = "needs an update" if calibration == HD_CALIBRATION_NEEDS_UPDATE else "needs manual input"
            raise DriverError("HD_CALIBRATION", f"the device is not calibrated ({why}): no forces will be rendered",
                              "put the stylus in the inkwell, then start again")  # fmt: skip
        self._device = dataclasses.replace(self._device, max_force=float(hd.get(HD_NOMINAL_MAX_FORCE)[0]),
                                           max_continuous_force=float(hd.get(HD_NOMINAL_MAX_CONTINUOUS_FORCE)[0]),
                                           max_stiffness=1e3 * float(hd.get(HD_NOMINAL_MAX_STIFFNESS)[0]),  # N/mm -> N/m
                                           max_damping=1e3 * float(hd.get(HD_NOMINAL_MAX_DAMPING)[0]))  # fmt: skip
        self.identity = {"model": (hd.hdGetString(HD_DEVICE_MODEL_TYPE) or b"").decode(errors="replace"),
                     "serial": (hd.hdGetString(HD_DEVICE_SERIAL_NUMBER) or b"").decode(errors="replace")}  # fmt: skip
        self.state[K.S.q : K.S.q + 3] = hd.get(HD_CURRENT_JOINT_ANGLES, 3)
        hd.check("reading the device's limits")
        hd.hdEnable(HD_FORCE_OUTPUT)
        hd.check("hdEnable(HD_FORCE_OUTPUT)")

    def run_scheduled(self, rig, groups) -> int:
        """Run ``rig``, (driver, loop) for each device, this one's first (loop: servo/scheduled.py
        ScheduledLoop, its tick's ``address`` and ``user`` table, ``rate_hz``, ``wait()``), in one
        HD scheduler callback until every loop is done; ``groups`` (n,) each device's fault group.
        Returns this device's ticks."""
        if len(rig) > MAX_DEVICES:
            raise DriverError("HD_SCHEDULER_FULL", f"{len(rig)} devices: one callback serves at most {MAX_DEVICES}", "run fewer devices")
        table = np.zeros(N_TABLE, dtype=np.int64)
        for slot, name in ((F_BEGIN, "hdBeginFrame"), (F_END, "hdEndFrame"), (F_GET_DOUBLES, "hdGetDoublev"), (F_GET_INTS, "hdGetIntegerv"),
                           (F_SET_DOUBLES, "hdSetDoublev"), (F_ERROR, "hdGetError"), (F_MAKE_CURRENT, "hdMakeCurrentDevice")):  # fmt: skip
            table[slot] = self.hd.address(name)
        table[T_TICK], table[T_DEVICES] = rig[0][1].address, len(rig)
        buffers = []
        for i, (driver, loop) in enumerate(rig):
            buttons = np.zeros(1, dtype=np.int32)
            driver.state[K.S.done] = driver.state[K.S.spread] = 0.0
            d = T_FIRST + DEVICE * i
            table[d + D_HANDLE], table[d + D_STATE], table[d + D_BUTTONS] = driver.handle, driver.state.ctypes.data, buttons.ctypes.data
            table[d + D_TICK_USER], table[d + D_GROUP] = loop.user, groups[i]
            buffers.append(buttons)
        callback = CALLBACK(servo_callback.address)
        self._keep = [table, buffers, callback, rig]
        self.hd.hdSetSchedulerRate(int(round(rig[0][1].rate_hz)))
        self.scheduled = self.hd.hdScheduleAsynchronous(callback, table.ctypes.data, HD_MAX_SCHEDULER_PRIORITY)
        self.hd.hdStartScheduler()
        self.hd.check("hdStartScheduler")
        ticks = rig[0][1].wait()
        for _, loop in rig[1:]:
            loop.wait()
        return ticks

    def close(self) -> None:
        """Stop the scheduler (the loop has ramped the force out), unschedule, release. Of
        several devices, the first to close stops the one scheduler; the one that scheduled the
        callback unschedules it."""
        hd = self.hd
        hd.hdStopScheduler()
        if self.scheduled is not None:
            hd.hdUnschedule(self.scheduled)
            self.scheduled = None
        self._release()

    def _release(self) -> None:
        if self.handle is not None:
            self.hd.hdDisableDevice(self.handle)
            self.handle = None

    def take_error(self) -> DriverError | None:
        """The first HD error the callback met, as a DriverError naming its code."""
        code = int(self.state[K.S.first_error])
        if not code:
            return None
        name, hint = error_name(code)
        tick, internal = int(self.state[K.S.first_error_tick]), int(self.state[K.S.internal_error])
        return DriverError(name, f"at tick {tick} (internal code {internal}); the force went to zero in that tick", hint)

    def describe(self) -> dict:
        return {"kind": self.name, "library": self.hd.path, "device_name": self.device_name, **self.identity}

    def device_info(self) -> DeviceInfo:
        return self._device
