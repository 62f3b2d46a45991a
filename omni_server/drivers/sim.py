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
from . import scripts
from .base import KIND_SIM, READ_ERROR, READ_OK, READ_STALE, Driver

# state
S_Q, S_QDOT = 0, 3
S_T = 6  # simulated time, s
S_FRAME = 7  # device frame counter
S_TARGET = 8  # current hand target (m), for inspection
S_HAND = 11  # current hand force (N)
N_STATE = 14

# params
P_MASS = 0  # kg, apparent mass at the tip
P_ROTOR = 1  # kg m^2, per joint
P_VISCOUS = 2  # N m s/rad
P_COULOMB = 3  # N m
P_TAU_MAX = 4  # N m per motor
P_ENCODER = 5  # rad per encoder count
P_HAND_K = 6  # N/m
P_HAND_B = 7  # N s/m
P_LIMIT_K = 8  # N m/rad
P_LIMIT_B = 9  # N m s/rad
P_SUBSTEPS = 10
P_NAN_TICK = 11  # -1: never
P_ERROR_TICK = 12
P_STUCK_TICK = 13
P_ARM = 14  # kinematics.Arm.params follow
N_PARAMS = P_ARM + kin.N_PARAMS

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
def sim_read(state, params, table, tick, q_out):
    """Encoder readings at the current simulated time. Returns (status, buttons)."""
    target = np.empty(3)
    buttons = _target(table, state[S_T], target)
    if tick == params[P_STUCK_TICK] or (params[P_STUCK_TICK] >= 0 and tick > params[P_STUCK_TICK]):
        return READ_STALE, buttons  # frames stop: the readings are the last ones, forever
    state[S_FRAME] += 1
    step = params[P_ENCODER]
    for i in range(3):
        q_out[i] = math.floor(state[S_Q + i] / step + 0.5) * step
    if tick == params[P_NAN_TICK]:
        q_out[1] = math.nan
    if tick == params[P_ERROR_TICK]:
        return READ_ERROR, buttons
    return READ_OK, buttons


@njit(cache=True, nogil=True)
def sim_write(state, params, table, tau, dt):
    """Apply the motor torques tau (3,) N m for one servo period dt (s)."""
    arm = params[P_ARM : P_ARM + kin.N_PARAMS]
    n = int(params[P_SUBSTEPS])
    h = dt / n
    m, rotor = params[P_MASS], params[P_ROTOR]
    q, qd = state[S_Q : S_Q + 3], state[S_QDOT : S_QDOT + 3]
    x, J, total, target = np.empty(3), np.empty((3, 3)), np.empty(3), np.empty(3)
    cap = params[P_TAU_MAX]
    for _ in range(n):
        kin.fk_into(q, arm, x)
        kin.jacobian_into(q, arm, J)
        _target(table, state[S_T], target)
        xd = J @ qd
        hand = params[P_HAND_K] * (target - x) - params[P_HAND_B] * xd
        for i in range(3):
            total[i] = min(cap, max(-cap, tau[i])) + (J[0, i] * hand[0] + J[1, i] * hand[1] + J[2, i] * hand[2])
            total[i] -= params[P_VISCOUS] * qd[i] + params[P_COULOMB] * math.tanh(qd[i] / COULOMB_WIDTH)
        lk, lb = params[P_LIMIT_K], params[P_LIMIT_B]
        total[0] += _limit_torque(q[0], arm[kin.P_WAIST_MIN], arm[kin.P_WAIST_MAX], qd[0], lk, lb)
        total[1] += _limit_torque(q[1], arm[kin.P_SHOULDER_MIN], arm[kin.P_SHOULDER_MAX], qd[1], lk, lb)
        elbow = _limit_torque(q[2] - q[1], arm[kin.P_ELBOW_MIN], arm[kin.P_ELBOW_MAX], qd[2] - qd[1], lk, lb)
        total[2] += elbow
        total[1] -= elbow  # the relative elbow stop pushes both links
        M = m * (J.T @ J)
        for i in range(3):
            M[i, i] += rotor
        qdd = kin.solve3(M, total)
        for i in range(3):
            qd[i] += h * qdd[i]
            q[i] += h * qd[i]
        state[S_T] += h
    state[S_TARGET : S_TARGET + 3] = target
    state[S_HAND : S_HAND + 3] = hand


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
        self.state[S_Q : S_Q + 3] = q0
        p = np.zeros(N_PARAMS)
        p[P_MASS], p[P_ROTOR], p[P_VISCOUS], p[P_COULOMB], p[P_TAU_MAX] = mass, rotor, viscous, coulomb, tau_max
        p[P_ENCODER] = encoder_resolution / arm.L1  # tip resolution over the lever arm
        p[P_HAND_K], p[P_HAND_B] = hand_stiffness, hand_damping
        p[P_LIMIT_K], p[P_LIMIT_B] = 50.0, 0.5
        p[P_SUBSTEPS] = substeps
        p[P_NAN_TICK], p[P_ERROR_TICK], p[P_STUCK_TICK] = nan_tick, error_tick, stuck_tick
        p[P_ARM:] = arm.params
        self.params = p

    @classmethod
    def from_config(cls, config, scene) -> "SimDriver":
        table, start = scripts.build(config, scene)
        d = config.driver
        return cls(config.device.arm, table, kin.inverse(start, config.device.arm), hand_stiffness=d.hand_stiffness, hand_damping=d.hand_damping)

    def initial_q(self) -> np.ndarray:
        return self.state[S_Q : S_Q + 3].copy()

    def describe(self) -> dict:
        return {"kind": self.name, "hand_stiffness": self.params[P_HAND_K], "mass": self.params[P_MASS]}
