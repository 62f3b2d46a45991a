"""The simulated device: the paper's 3-DOF arm as a physical system, held by a simulated hand.

Model (SI units), integrated with semi-implicit Euler in ``substeps`` per servo period:

    M(q) qddot = sat(tau_motor) + J^T F_hand - b_j qdot - c_j tanh(qdot / w) + tau_limits
    M(q) = m J^T J + I_r 1            (tip mass m ~ 45 g plus a small rotor inertia)
    F_hand = k_h (target(t) - x) - b_h xdot

The rendered torques act through ``sat`` (motor saturation); the joint limits are stiff
spring-dampers; the encoders quantise q to ``encoder_step`` rad (0.055 mm at the tip). The hand
is a spring, so against a wall the device stops where the two springs balance: it penetrates
F_hand / k_wall. Faults can be injected at a tick: a NaN reading, a driver error, or a stuck
encoder (the device's frame counter stops advancing).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .. import kinematics as kin
from ..device import DeviceInfo
from ..words import Layout, copy_into, f8
from . import scripts
from .base import KIND_SIM, READ_ERROR, READ_OK, READ_STALE, Driver

STATE = Layout("SimState",
               f8("q", "joint angles (rad)", 3),
               f8("qdot", "joint velocities (rad/s)", 3),
               f8("t", "simulated time (s)"),
               f8("frame", "device frame counter"),
               f8("target", "current hand target (m), for inspection", 3),
               f8("hand", "current hand force (N)", 3))  # fmt: skip
S = STATE.at
N_STATE = STATE.size

PARAMS = Layout("SimParams",
                f8("mass", "kg, apparent mass at the tip"),
                f8("rotor", "kg m^2, per joint"),
                f8("viscous", "N m s/rad"),
                f8("coulomb", "N m"),
                f8("tau_max", "N m per motor"),
                f8("encoder", "rad per encoder count"),
                f8("hand_k", "N/m"),
                f8("hand_b", "N s/m"),
                f8("limit_k", "N m/rad"),
                f8("limit_b", "N m s/rad"),
                f8("substeps", "integration steps per servo period"),
                f8("nan_tick", "a NaN reading at this tick (-1: never)"),
                f8("error_tick", "a driver error at this tick (-1: never)"),
                f8("stuck_tick", "the frame counter stops at this tick (-1: never)"),
                f8("arm", "kinematics.Arm.params", kin.N_PARAMS))  # fmt: skip
P = PARAMS.at
N_PARAMS = PARAMS.size

COULOMB_WIDTH = 0.01  # rad/s: smooths the sign of Coulomb friction


@njit(cache=True, nogil=True)
def _target(table, t, out):
    """Hand target at time t (s) from rows (t, x, y, z, buttons), linear in between; returns buttons."""
    n = table.shape[0]
    if t <= table[0, 0] or n == 1:
        k, a = 0, 0.0
    elif t >= table[n - 1, 0]:
        k, a = n - 2, 1.0
    else:
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if table[mid, 0] <= t:
                lo = mid
            else:
                hi = mid
        k = lo
        a = (t - table[k, 0]) / (table[k + 1, 0] - table[k, 0])
    k1 = min(k + 1, n - 1)
    for i in range(3):
        out[i] = table[k, 1 + i] + a * (table[k1, 1 + i] - table[k, 1 + i])
    return int(table[k if a < 0.5 else k1, 4])


@njit(cache=True, nogil=True)
def _limit_torque(value, lo, hi, rate, k, b):
    if value < lo:
        return k * (lo - value) - b * min(rate, 0.0)
    if value > hi:
        return k * (hi - value) - b * max(rate, 0.0)
    return 0.0


@njit(cache=True, nogil=True)
def sim_read(state, params, table, tick, q_out, pose_out):
    """Encoder readings at the current simulated time into ``q_out`` (3,) rad; the sim measures
    no stylus pose (``pose_out`` keeps its NaN). Returns (status, buttons, flags: none)."""
    target = np.empty(3)
    buttons = _target(table, state[S.t], target)
    if tick == params[P.stuck_tick] or (params[P.stuck_tick] >= 0 and tick > params[P.stuck_tick]):
        return READ_STALE, buttons, 0  # frames stop: the readings are the last ones, forever
    state[S.frame] += 1
    step = params[P.encoder]
    for i in range(3):
        q_out[i] = math.floor(state[S.q + i] / step + 0.5) * step
    if tick == params[P.nan_tick]:
        q_out[1] = math.nan
    if tick == params[P.error_tick]:
        return READ_ERROR, buttons, 0
    return READ_OK, buttons, 0


@njit(cache=True, nogil=True)
def sim_write(state, params, table, tau, dt):
    """Apply the motor torques tau (3,) N m for one servo period dt (s)."""
    arm = params[P.arm : P.arm + kin.N_PARAMS]
    n = int(params[P.substeps])
    h = dt / n
    m, rotor = params[P.mass], params[P.rotor]
    q, qd = state[S.q : S.q + 3], state[S.qdot : S.qdot + 3]
    x, J, M, total, target, hand = np.empty(3), np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3), np.empty(3)
    cap = params[P.tau_max]
    for _ in range(n):
        kin.fk_into(q, arm, x)
        kin.jacobian_into(q, arm, J)
        _target(table, state[S.t], target)
        # Written out, as the loop's own kernels are: numpy's array expressions and matrix
        # products would cost this kernel seconds more to compile.
        for i in range(3):
            xd = J[i, 0] * qd[0] + J[i, 1] * qd[1] + J[i, 2] * qd[2]
            hand[i] = params[P.hand_k] * (target[i] - x[i]) - params[P.hand_b] * xd
        for i in range(3):
            total[i] = min(cap, max(-cap, tau[i])) + (J[0, i] * hand[0] + J[1, i] * hand[1] + J[2, i] * hand[2])
            total[i] -= params[P.viscous] * qd[i] + params[P.coulomb] * math.tanh(qd[i] / COULOMB_WIDTH)
        lk, lb = params[P.limit_k], params[P.limit_b]
        total[0] += _limit_torque(q[0], arm[kin.AP.waist_min], arm[kin.AP.waist_max], qd[0], lk, lb)
        total[1] += _limit_torque(q[1], arm[kin.AP.shoulder_min], arm[kin.AP.shoulder_max], qd[1], lk, lb)
        elbow = _limit_torque(q[2] - q[1], arm[kin.AP.elbow_min], arm[kin.AP.elbow_max], qd[2] - qd[1], lk, lb)
        total[2] += elbow
        total[1] -= elbow  # the relative elbow stop pushes both links
        for i in range(3):  # M = m J^T J, and the rotors' inertia on the diagonal
            for j in range(3):
                M[i, j] = m * (J[0, i] * J[0, j] + J[1, i] * J[1, j] + J[2, i] * J[2, j])
            M[i, i] += rotor
        qdd = kin.solve3(M, total)
        for i in range(3):
            qd[i] += h * qdd[i]
            q[i] += h * qd[i]
        state[S.t] += h
    copy_into(state[S.target : S.target + 3], target)
    copy_into(state[S.hand : S.hand + 3], hand)


class SimDriver(Driver):
    """A simulated PHANToM OMNI held by a scripted hand (``drivers.scripts`` makes the table)."""

    kind = KIND_SIM
    name = "sim"

    def __init__(self, arm: kin.Arm, table: np.ndarray, q0, *, mass=0.045, rotor=2e-5, viscous=2e-4, coulomb=1e-3,
                 tau_max=0.5, encoder_resolution=0.055e-3, hand_stiffness=200.0, hand_damping=0.5,
                 substeps=4, nan_tick=-1, error_tick=-1, stuck_tick=-1):  # fmt: skip
        super().__init__()
        self.arm = arm
        self.table = np.ascontiguousarray(table, dtype=np.float64)
        self.state = np.zeros(N_STATE)
        self.state[S.q : S.q + 3] = q0
        p = np.zeros(N_PARAMS)
        p[P.mass], p[P.rotor], p[P.viscous], p[P.coulomb], p[P.tau_max] = mass, rotor, viscous, coulomb, tau_max
        p[P.encoder] = encoder_resolution / arm.L1  # tip resolution over the lever arm
        p[P.hand_k], p[P.hand_b] = hand_stiffness, hand_damping
        p[P.limit_k], p[P.limit_b] = 50.0, 0.5
        p[P.substeps] = substeps
        p[P.nan_tick], p[P.error_tick], p[P.stuck_tick] = nan_tick, error_tick, stuck_tick
        p[P.arm:] = arm.params
        self.params = p

    @classmethod
    def from_config(cls, config, scene) -> "SimDriver":
        d, arm = config.driver.sim, config.device.arm
        # "limp": no hand holds the stylus; only the motors move it (a teleoperation slave).
        limp = d.script == "limp"
        hand = {"hand_stiffness": 0.0 if limp else d.hand_stiffness, "hand_damping": 0.0 if limp else d.hand_damping}
        table, start = scripts.build(config, scene)
        return cls(arm, table, kin.inverse(start, arm), **hand)

    def initial_q(self) -> np.ndarray:
        return self.state[S.q : S.q + 3].copy()

    def device_info(self) -> DeviceInfo:
        # A simulated Omni: its two buttons scripted, no gimbal, no limits beyond the configuration's.
        return DeviceInfo(buttons=2)

    def describe(self) -> dict:
        return {"kind": self.name, "hand_stiffness": self.params[P.hand_k], "mass": self.params[P.mass]}
