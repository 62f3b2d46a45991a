"""The servo loop: nopython, nogil numba code that owns the timing and never needs the GIL.

Each tick, at an absolute deadline (busy-wait, or sleep then spin):
  1. driver read          (q, buttons, status)
  2. kinematics           x = f(q) (eq. 2), J (eq. 15), both placed in the scene by the base's
                          pose; xdot = J qdot (eq. 14), |det J| (eq. 20)
  3. rendering            proxy and penalty force on the scene mesh, near objects only
  4. safety               remote force, passivity, faults -> zero, ramps, clamps (peak, heat)
  5. tau = J^T F          (eq. 19)
  6. driver write
  7. a tick record into the ring

The shell talks to the loop through arrays only, handed over as one ``LoopArgs`` bundle: the
driver's arrays, the words shared with the shell (``control`` below, the safety parameters,
``feedback``: tip, proxy and mesh slot, for the scene thread), the geometry (exchange and mesh
arena, servo/shared.py) and the ring. Three layers:
``servo_tick`` is steps 1-6 and the record without a clock (``recording.resim`` replays a
recording through it); ``loop_tick`` adds the watchdogs, the geometry exchange and the ring;
``run_rig`` adds the clock, for one device or several, and a teleoperation coupling. A device
whose own scheduler keeps the time calls ``loop_tick``
from its callback instead (``drivers/openhaptics.py``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from .. import faults
from .. import kinematics as kin
from ..words import Layout, Words, copy_into, f8, i8
from ..drivers.base import READ_OK, DriverIO
from ..drivers.dispatch import driver_read, driver_write
from ..rendering import force as rf
from ..rendering.passivity import N_PASSIVITY_STATE, passivity_applied, passivity_control, passivity_scene
from ..rendering.coupling import CP, IN_USE, INBOX, LOCAL, MASTER, PS, SCRATCH, couple, remote_couple
from ..rendering.safety import N_SAFETY_STATE, SP, SS, apply_safety
from .record import T
from .clock import monotonic_ns, next_deadline, wait_until
from ..rendering.layout import N_COVER
from .shared import GM, Geometry, RingArrays, feedback_publish, fence, ring_publish, scene_view, take_geometry

#: The loop's control words: written by the shell (commands) down to ``vel_alpha``, by the loop
#: (status) from ``running`` on.
CONTROL = Layout("Control",
                 i8("stop", "1: ramp the force out, then stop"),
                 i8("max_ticks", "stop after this many ticks (-1: run until told)"),
                 i8("period_ns", "the servo period"),
                 i8("spin_ns", "sleep mode: busy-wait this long before each deadline; >= period: pure busy-wait"),
                 i8("edge_heartbeat_ns", "the edge thread's last sign of life"),
                 i8("edge_timeout_ns", "0: not watched"),
                 i8("overrun_streak", "this many late ticks in a row is a fault"),
                 i8("passivity", "1: passivity controller on"),
                 f8("max_damping", "N s/m, bound of the passivity controller"),
                 f8("ext_force", "N, a remote client's force ...", 3),
                 i8("ext_expiry_ns", "... valid until this time"),
                 f8("vel_alpha", "velocity filter coefficient in (0, 1]"),
                 i8("running", "1 while the loop runs"),
                 i8("ticks", "ticks run so far"),
                 i8("missed", "deadlines missed (see clock.missed_deadlines)"),
                 i8("last_flags", "the last tick's flags"),
                 i8("exit", "why the loop stopped: EXIT_MAX_TICKS, EXIT_STOP"),
                 i8("start_ns", "when the first tick started"))  # fmt: skip
CT = CONTROL.at
N_CONTROL = CONTROL.size

#: The proxy may slide this many ticks' worth of the velocity limit in one tick: enough to keep up
#: with any tip under the limit, sliding over a surface.
SLIDE_PERIODS = 2.0

EXIT_MAX_TICKS = 1
EXIT_STOP = 2

#: The environment's faults: the loop's watchdogs see them, the tick kernel only obeys them (and
#: a re-simulation takes them from the recording). GEOMETRY_STALE is set only in recordings of
#: versions whose loop waited on the scene thread; their re-simulation obeys it too. ALL_OBJECTS
#: changes nothing but itself: a re-simulation, which always renders on every object, copies it.
ENVIRONMENT = (faults.GEOMETRY_STALE | faults.EDGE_DEAD | faults.OVERRUN | faults.SHUTDOWN | faults.ALL_OBJECTS | faults.GROUP
               | faults.TELEOP_LINK | faults.TDPA)

#: Loop state carried from tick to tick, and the tick's working vectors.
LOOP_STATE = Layout("LoopState",
                    f8("q", "joint angles (rad)", 3),
                    f8("q_last", "the last good reading (rad)", 3),
                    f8("qdot", "filtered joint velocities (rad/s)", 3),
                    f8("x", "tip (m)", 3),
                    f8("xdot", "tip velocity (m/s)", 3),
                    f8("j", "the Jacobian, row-major", 9),
                    f8("tau", "joint torques (N m)", 3),
                    f8("force", "the force before safety (N)", 3),
                    f8("safe_force", "the force sent (N)", 3),
                    f8("good_q", "1 once a good reading came"),
                    f8("version", "scene version rendered last (-1: none)"),
                    f8("out", "the rendering kernel's output (rendering/force.py)", rf.N_OUT),
                    f8("render", "the rendering kernel's state", rf.N_STATE),
                    f8("safety", "the safety kernel's state", N_SAFETY_STATE),
                    f8("passivity", "the passivity controller's state", N_PASSIVITY_STATE),
                    f8("pose", "gimbal angles (rad), stylus quaternion", 7))  # fmt: skip
LS = LOOP_STATE.at
N_LOOP_STATE = LOOP_STATE.size


def loop_state() -> np.ndarray:
    """The state of a loop that has not run a tick yet."""
    ls = np.zeros(N_LOOP_STATE)
    ls[LS.version] = -1.0
    ls[LS.pose : LS.pose + 7] = np.nan  # not measured, unless the driver says otherwise
    return ls


def arm_params(arm) -> np.ndarray:
    """The arm's parameters (kinematics ARM_PARAMS) as the loop takes them: a writable copy of the
    frozen ``arm.params``. numba types a read-only array apart, and a device's scheduler hands the
    loop writable views of its arrays (servo/scheduled.py), so with the frozen one each kind of
    driver compiled a whole copy of the loop of its own."""
    return np.array(arm.params)


@njit(cache=True, nogil=True)
def write_record(rec, row, tick, ls, ext, buttons, manip, geometry, flags):
    """Row ``row`` of ``rec`` (f8/i8 record views) from tick ``tick``'s loop state ``ls``, the
    remote force ``ext`` (3,) N, the stylus buttons, |det J| (m^3), the cover's source tick and the
    flags; the timing fields are the caller's."""
    rec_f8, rec_i8 = rec.f8, rec.i8
    rout = ls[LS.out : LS.out + rf.N_OUT]
    rec_i8[row, T.tick] = tick
    for i in range(3):
        rec_f8[row, T.q + i], rec_f8[row, T.qdot + i] = ls[LS.q + i], ls[LS.qdot + i]
        rec_f8[row, T.x + i], rec_f8[row, T.xdot + i] = ls[LS.x + i], ls[LS.xdot + i]
        rec_f8[row, T.proxy + i] = rout[rf.OUT.proxy + i]
        rec_f8[row, T.force + i], rec_f8[row, T.tau + i] = ls[LS.safe_force + i], ls[LS.tau + i]
        rec_f8[row, T.f_ext + i] = ext[i]
        rec_f8[row, T.normal + i] = rout[rf.OUT.normal + i]
    rec_f8[row, T.depth] = rout[rf.OUT.depth]
    rec_i8[row, T.object] = int(rout[rf.OUT.object])
    rec_i8[row, T.geometry] = geometry
    rec_i8[row, T.buttons] = buttons
    rec_f8[row, T.manipulability] = manip
    for i in range(3):
        rec_f8[row, T.gimbal + i] = ls[LS.pose + i]
    for i in range(4):
        rec_f8[row, T.orientation + i] = ls[LS.pose + 3 + i]
    rec_i8[row, T.flags] = flags


class Servo(NamedTuple):
    """What a tick works on: the driver's arrays, the arm's parameters (kinematics ARM_PARAMS),
    its base's pose in the scene (kinematics.BASE_POSE), the control words (CONTROL), the safety
    parameters (safety.PARAMS) and the loop's state (LOOP_STATE)."""

    driver: DriverIO
    arm: np.ndarray
    base: np.ndarray
    control: Words
    safety: np.ndarray
    ls: np.ndarray


@njit(cache=True, nogil=True, inline="always")
def servo_tick(servo, scene, tick, env, ext, rec, row):
    """Steps 1-6 of tick ``tick`` of ``servo`` (a Servo) and its record in row ``row`` of ``rec``
    (a RingArrays or any pair of f8/i8 record views), all but the timing fields; ``scene`` a
    SceneView. Time enters only through ``env`` (ENVIRONMENT bits: stale geometry, watchdogs,
    shutdown) and ``ext`` (3,) N, the remote force in effect, so the same inputs give the same
    tick, bit for bit, live or re-simulated. Returns the tick's flags."""
    driver, arm, base, control, safety, ls = servo
    q, q_last, qdot = ls[LS.q : LS.q + 3], ls[LS.q_last : LS.q_last + 3], ls[LS.qdot : LS.qdot + 3]
    x, xdot, J = ls[LS.x : LS.x + 3], ls[LS.xdot : LS.xdot + 3], ls[LS.j : LS.j + 9].reshape((3, 3))
    tau, force, safe_force = ls[LS.tau : LS.tau + 3], ls[LS.force : LS.force + 3], ls[LS.safe_force : LS.safe_force + 3]
    rout, rstate = ls[LS.out : LS.out + rf.N_OUT], ls[LS.render : LS.render + rf.N_STATE]
    sstate, pstate = ls[LS.safety : LS.safety + N_SAFETY_STATE], ls[LS.passivity : LS.passivity + N_PASSIVITY_STATE]
    # Each bundle is unpacked once: every read of an array out of a bundle costs its reference
    # count a round trip, and a tick reads these dozens of times.
    c_f8, c_i8 = control
    meta, mesh, near, every, materials, effects = scene
    dt = c_i8[CT.period_ns] * 1e-9
    flags = env

    # 1. driver read
    pose = ls[LS.pose : LS.pose + 7]
    status, buttons, driver_flags = driver_read(driver, tick, q, pose)
    flags |= driver_flags
    finite = math.isfinite(q[0]) and math.isfinite(q[1]) and math.isfinite(q[2])
    if status != READ_OK or not finite:
        flags |= faults.DRIVER_ERROR
        copy_into(q, q_last)  # keep rendering from the last good reading; the force is zero anyway
    elif ls[LS.good_q] != 0.0:
        for i in range(3):
            qdot[i] += c_f8[CT.vel_alpha] * ((q[i] - q_last[i]) / dt - qdot[i])
    if status == READ_OK and finite:
        copy_into(q_last, q)
        ls[LS.good_q] = 1.0

    # 2. kinematics, then into the scene's frame: the tip, proxy, force and record are the scene's
    kin.fk_into(q, arm, x)
    kin.jacobian_into(q, arm, J)
    kin.to_scene_into(base, x, J)
    for i in range(3):
        xdot[i] = J[i, 0] * qdot[0] + J[i, 1] * qdot[1] + J[i, 2] * qdot[2]
    manip = abs(J[0, 0] * (J[1, 1] * J[2, 2] - J[1, 2] * J[2, 1]) - J[0, 1] * (J[1, 0] * J[2, 2] - J[1, 2] * J[2, 0])
                + J[0, 2] * (J[1, 0] * J[2, 1] - J[1, 1] * J[2, 0]))  # fmt: skip
    if tick == 0:
        copy_into(rstate[rf.ST.proxy : rf.ST.proxy + 3], x)

    # 3. rendering on the scene mesh
    new_scene = meta.i8[GM.version] != ls[LS.version]
    if new_scene:
        # The proxy stays where it was: where the new scene has the same surface, the contact
        # goes on (docs/rendering.md, "A new scene").
        ls[LS.version] = meta.i8[GM.version]
        rstate[rf.ST.sliding] = rstate[rf.ST.contact] = 0.0
    # The proxy slides no faster than a hand may move, and not at all while the tip is faster
    # (its force is off then): it holds the side the tip came in by.
    v_max = safety[SP.max_velocity]
    max_slide = 0.0 if xdot[0] ** 2 + xdot[1] ** 2 + xdot[2] ** 2 > v_max * v_max else SLIDE_PERIODS * v_max * dt
    # The scene thread's near objects serve while their cover holds the proxy's reach; past it
    # (the thread is late, or the hand outran it) every object does, with the same result.
    objects, n_objects = near, meta.i8[GM.n_near]
    if not rf.covered(rstate[rf.ST.proxy : rf.ST.proxy + 3], x, max_slide, meta.f8[GM.cover : GM.cover + N_COVER]):
        objects, n_objects = every, meta.i8[GM.n_objects]
        flags |= faults.ALL_OBJECTS
    rf.render(x, xdot, rf.World(mesh, materials, effects, meta.i8[GM.n_effects]), objects, n_objects, max_slide, rstate, rout)
    flags |= int(rout[rf.OUT.flags])

    # 4. safety: passivity on the scene's force, the remote force, then the safety kernel
    for i in range(3):
        force[i] = rout[rf.OUT.force + i]
    if c_i8[CT.passivity] != 0.0 and passivity_control(force, x, xdot, dt, c_f8[CT.max_damping], pstate) > 0.0:
        flags |= faults.PASSIVITY
    passivity_scene(force, pstate)
    for i in range(3):
        force[i] += ext[i]
    if new_scene:
        # Never a kick: the force starts from the last one sent and ramps to the new scene's.
        sent = math.sqrt(safe_force[0] ** 2 + safe_force[1] ** 2 + safe_force[2] ** 2)
        wanted = math.sqrt(force[0] ** 2 + force[1] ** 2 + force[2] ** 2)
        if wanted > sent:
            sstate[SS.gain] = min(sstate[SS.gain], sent / wanted)
    flags = apply_safety(force, x, xdot, flags, safety, sstate, safe_force)
    passivity_applied(force, safe_force, pstate)

    # 5-6. torques to the driver
    kin.torques_into(J, safe_force, tau)
    driver_write(driver, tau, dt)

    write_record(rec, row, tick, ls, ext, buttons, manip, meta.i8[GM.source], flags)
    return flags


class LoopArgs(NamedTuple):
    """Everything the loop takes: what its ticks work on (a Servo), the ``feedback`` words for
    the scene thread (shared.FEEDBACK), the geometry and the ring."""

    servo: Servo
    feedback: Words
    geometry: Geometry
    ring: RingArrays


class Scratch(NamedTuple):
    """Per-loop scratch: ``ts`` (2,) int64 for the clock, ``ext`` (3,) N the remote force in
    effect, ``coupled`` (3,) N a coupling's force on the device about to tick (run_rig's)."""

    ts: np.ndarray
    ext: np.ndarray
    coupled: np.ndarray


@njit(cache=True, nogil=True)
def scratch():
    return Scratch(np.zeros(2, dtype=np.int64), np.zeros(3), np.zeros(3))


#: Loop counters carried from tick to tick by whoever owns the clock.
LOOP_COUNTERS = Layout("LoopCounters",
                       i8("tick", "the next tick's index"),
                       i8("active", "the private geometry slot in use"),
                       i8("streak", "late ticks in a row"),
                       i8("missed", "deadlines missed"),
                       i8("deadline", "the next tick's deadline (ns)"))  # fmt: skip
LC = LOOP_COUNTERS.at
N_LOOP_COUNTERS = LOOP_COUNTERS.size


@njit(cache=True, nogil=True)
def loop_start(control, lc, now):
    """The first tick's deadline is ``now``."""
    lc[:] = 0
    lc[LC.deadline] = now
    control.i8[CT.start_ns] = now
    control.i8[CT.running] = 1


@njit(cache=True, nogil=True)
def loop_tick(args, lc, work, now, imposed):
    """One tick of ``args`` (LoopArgs) started at ``now`` (ns) against the deadline in ``lc``
    (LOOP_COUNTERS; the clock's owner sets the next one): the watchdogs, the freshest geometry
    words and the mesh they name, ``servo_tick``, the record into the ring, the feedback.
    ``imposed``: ENVIRONMENT bits from outside the device (faults.GROUP). Returns True once the
    loop is done (shutdown ramped out)."""
    servo, feedback, geometry, ring = args  # once each, as in servo_tick
    control, ls = servo.control, servo.ls
    c_f8, c_i8 = control
    ring_f8, ring_i8, head = ring
    ext, ts = work.ext, work.ts
    period = c_i8[CT.period_ns]
    tick = lc[LC.tick]
    late_by = now - lc[LC.deadline]
    if late_by > period:
        lc[LC.missed] += late_by // period
        lc[LC.streak] += 1
    else:
        lc[LC.streak] = 0

    exchanged, private, arena, every = geometry
    active = take_geometry(exchanged, private, lc[LC.active])
    lc[LC.active] = active
    scene = scene_view(private, arena, every, active)
    meta_i8 = scene.meta.i8
    env = imposed
    if c_i8[CT.edge_timeout_ns] > 0 and now - c_i8[CT.edge_heartbeat_ns] > c_i8[CT.edge_timeout_ns]:
        env |= faults.EDGE_DEAD
    if lc[LC.streak] >= c_i8[CT.overrun_streak]:
        env |= faults.OVERRUN
    if c_i8[CT.stop] != 0 or (c_i8[CT.max_ticks] >= 0 and tick >= c_i8[CT.max_ticks]):
        env |= faults.SHUTDOWN
    live = now < c_i8[CT.ext_expiry_ns]
    for i in range(3):  # the remote force and a coupling's: the record keeps their sum (f_ext)
        ext[i] = (c_f8[CT.ext_force + i] if live else 0.0) + work.coupled[i]

    row = head[0] % ring_f8.shape[0]
    flags = servo_tick(servo, scene, tick, env, ext, ring, row)
    ring_i8[row, T.t_ns], ring_i8[row, T.period_error_ns] = now, late_by
    ring_i8[row, T.compute_ns] = monotonic_ns(ts) - now
    ring_publish(head)
    feedback_publish(feedback, tick, now, ls[LS.x : LS.x + 3], ls[LS.out + rf.OUT.proxy : LS.out + rf.OUT.proxy + 3],
                     meta_i8[GM.slot])  # fmt: skip

    lc[LC.tick] = tick + 1
    c_i8[CT.ticks], c_i8[CT.missed], c_i8[CT.last_flags] = tick + 1, lc[LC.missed], flags
    if flags & faults.SHUTDOWN and ls[LS.safety + SS.gain] == 0.0:
        c_i8[CT.exit] = EXIT_STOP if c_i8[CT.stop] != 0 else EXIT_MAX_TICKS
        c_i8[CT.running] = 0
        return True
    return False


@njit(cache=True, nogil=True)
def take_peer(link):
    """If the transport wrote a new, untorn sample into ``link``'s INBOX (rendering/coupling.py
    PEER rows), copy it to IN_USE; else keep the one in use (retried next tick)."""
    i8 = link.i8
    lock = i8[INBOX, PS.lock]
    if lock == i8[IN_USE, PS.lock] or lock % 2 == 1:
        return
    fence()
    copy_into(i8[SCRATCH, :], i8[INBOX, :])
    fence()
    if i8[INBOX, PS.lock] == lock:
        copy_into(i8[IN_USE, :], i8[SCRATCH, :])


@njit(cache=True, nogil=True)
def _coupling(rig, lcs, params, state, link, pulls, now):
    """The coupling's force on each device this period into ``pulls`` (n, 3) N, from the
    master's and the slave's last ticks (rendering/coupling.py), or, for one side of a remote
    pair, from its device's last tick and the peer's sample in ``link``; none (its zeros) until
    they have ticked. Returns the ENVIRONMENT bits for the remote side's device (TELEOP_LINK, TDPA)."""
    m, sl = int(params[CP.master]), int(params[CP.slave])
    if params[CP.role] != LOCAL:
        d = m if params[CP.role] == MASTER else sl
        if lcs[d, LC.tick] == 0:
            return 0
        take_peer(link)
        ls, ring = rig[d].servo.ls, rig[d].ring
        last = (ring.head[0] - 1) % ring.i8.shape[0]
        dt = rig[d].servo.control.i8[CT.period_ns] * 1e-9
        # What the safety kernel let through of the last tick's force, which it only ever scales.
        asked = math.sqrt(ls[LS.force] ** 2 + ls[LS.force + 1] ** 2 + ls[LS.force + 2] ** 2)
        sent = math.sqrt(ls[LS.safe_force] ** 2 + ls[LS.safe_force + 1] ** 2 + ls[LS.safe_force + 2] ** 2)
        held = min(sent / asked, 1.0) if asked > 0.0 else 0.0
        return remote_couple(params, state, Words(link.f8[IN_USE], link.i8[IN_USE]), now, dt, ls[LS.x : LS.x + 3], ls[LS.xdot : LS.xdot + 3],
                             ring.i8[last, T.buttons], ls[LS.out + rf.OUT.force : LS.out + rf.OUT.force + 3], held, pulls[d],
                             link.f8[SCRATCH, :6])  # fmt: skip
    if m < 0 or lcs[m, LC.tick] == 0 or lcs[sl, LC.tick] == 0:
        return 0
    lm, ls_ = rig[m].servo.ls, rig[sl].servo.ls
    ring_m = rig[m].ring
    last = (ring_m.head[0] - 1) % ring_m.i8.shape[0]
    couple(params, state, lm[LS.x : LS.x + 3], lm[LS.xdot : LS.xdot + 3], ring_m.i8[last, T.buttons],
           ls_[LS.x : LS.x + 3], ls_[LS.xdot : LS.xdot + 3], ls_[LS.out + rf.OUT.force : LS.out + rf.OUT.force + 3], pulls[m], pulls[sl])  # fmt: skip
    return 0


@njit(cache=True, nogil=True)
def run_rig(rig, groups, coupling, coupling_state, link):
    """Run ticks of every device of ``rig`` (a tuple of LoopArgs of one type, one per device: one
    driver kind; numba's literal_unroll over them crashed after ~1,600 ticks) on one clock,
    as OpenHaptics' scheduler runs every device in one callback: at each deadline, each device's
    tick in turn, each with its own proxy, force, safety state, ramp and faults. The first
    device's control words keep the clock (period, spin).

    ``groups`` (n,) int64, each device's fault group: a fault that zeroed one device's force
    (faults.GROUP_SPREAD) sets faults.GROUP, which zeroes the force too, on the others of its
    group: in the same tick on those after it in ``rig``, in the next on those before.

    ``coupling`` (rendering/coupling.py PARAMS, or None) may couple two of the devices, master and slave:
    each period their coupling forces, from both devices' last ticks, join each one's remote
    force (``ext``, recorded as ``f_ext``), so a re-simulation gets them from the record;
    ``coupling_state`` is its STATE. A remote side's coupling (role MASTER or SLAVE) takes the
    peer's samples from ``link`` (rendering/coupling.py ``peer_link``; unused otherwise) and
    imposes TELEOP_LINK and TDPA on its device. The loop ends once every device is done;
    returns the first's ticks."""
    s, n = scratch(), len(rig)
    pulls = np.zeros((n, 3))
    lcs = np.zeros((n, N_LOOP_COUNTERS), dtype=np.int64)
    spread = np.zeros(n, dtype=np.int64)  # each device's last tick's own zeroing faults
    done = np.zeros(n, dtype=np.bool_)
    clock = rig[0].servo.control
    now = monotonic_ns(s.ts)
    for i in range(n):
        loop_start(rig[i].servo.control, lcs[i], now)
    while True:
        now = wait_until(lcs[0, LC.deadline], clock.i8[CT.spin_ns], s.ts)
        link_flags = np.int64(0)  # not a literal 0: loop_tick compiles for one type
        if coupling is not None:  # pruned when compiled for a rig without one: none of its code
            link_flags = _coupling(rig, lcs, coupling, coupling_state, link, pulls, now)
        for i in range(n):
            args = rig[i]
            if not done[i]:
                copy_into(s.coupled, pulls[i])
                imposed = link_flags
                for j in range(n):
                    if j != i and groups[j] == groups[i] and spread[j] != 0:
                        imposed |= faults.GROUP
                lcs[i, LC.deadline] = lcs[0, LC.deadline]
                # Each device's tick from its own start: its compute time is its own.
                done[i] = loop_tick(args, lcs[i], s, now if i == 0 else monotonic_ns(s.ts), imposed)
                spread[i] = args.servo.control.i8[CT.last_flags] & faults.GROUP_SPREAD
        if done.all():
            break
        lcs[0, LC.deadline] = next_deadline(lcs[0, LC.deadline], now, clock.i8[CT.period_ns])
    return lcs[0, LC.tick]
