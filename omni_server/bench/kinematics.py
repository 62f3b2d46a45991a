"""``omni-server bench kinematics``: per-tick and batch cost of eqs. 2, 15 and 19, numba vs numpy."""

from __future__ import annotations

import os
import time

import numpy as np
from numba import njit

from .. import kinematics as kin
from . import median_s, per_call_ns

BATCH = 1_000_000
#: Rounds of the batch comparison; each times one numba and one numpy call, back to back.
ROUNDS = 9


def numpy_forward_jacobian(Q: np.ndarray, arm: kin.Arm) -> tuple[np.ndarray, np.ndarray]:
    """The plain numpy comparison: eqs. 2 and 15 vectorised over (N, 3) rad."""
    s, c = np.sin(Q), np.cos(Q)
    s1, s2, s3 = s.T
    c1, c2, c3 = c.T
    reach = arm.L1 * c2 + arm.L2 * s3
    X = np.stack([-s1 * reach, arm.L3 - arm.L2 * c3 + arm.L1 * s2, -arm.L4 + c1 * reach], axis=-1)
    J = np.empty((len(Q), 3, 3))
    J[:, 0] = np.stack([-c1 * reach, arm.L1 * s1 * s2, -arm.L2 * c3 * s1], axis=-1)
    J[:, 1] = np.stack([np.zeros_like(c2), arm.L1 * c2, arm.L2 * s3], axis=-1)
    J[:, 2] = np.stack([-s1 * reach, -arm.L1 * s2 * c1, arm.L2 * c3 * c1], axis=-1)
    return X, J


def numpy_tick(q: np.ndarray, F: np.ndarray, arm: kin.Arm):
    X, J = numpy_forward_jacobian(q[None, :], arm)
    return X[0], J[0], J[0].T @ F


@njit(cache=True, nogil=True)
def _jitted_caller(Q, F, p, x, J, tau):
    """Calls the tick kernel once per row, as the servo loop will; returns a checksum."""
    acc = 0.0
    for i in range(Q.shape[0]):
        kin.tick_into(Q[i], F, p, x, J, tau)
        acc += tau[0]
    return acc


def _timed(fn) -> tuple[float, float]:
    """(wall s, this thread's CPU s) of one ``fn()``. The CPU clock leaves out the time the
    kernel sat descheduled behind other work on this 2-core machine; the wall clock does not."""
    w0, c0 = time.perf_counter(), time.thread_time()
    fn()
    return time.perf_counter() - w0, time.thread_time() - c0


def side_by_side(numba_fn, numpy_fn, rounds: int = ROUNDS) -> np.ndarray:
    """(rounds, 4) s: numba wall, numba CPU, numpy wall, numpy CPU, the two timed in the same
    round (order alternating) so that both see the same load; a burst of other work then moves
    one round's pair, not a whole side of the comparison."""
    numba_fn(), numpy_fn()  # compiled, pages touched
    out = np.empty((rounds, 4))
    for r in range(rounds):
        if r % 2:
            out[r, 2:], out[r, :2] = _timed(numpy_fn), _timed(numba_fn)
        else:
            out[r, :2], out[r, 2:] = _timed(numba_fn), _timed(numpy_fn)
    return out


def run(config, args) -> dict:
    # OMNI_BENCH_QUICK=1: a smoke run for the tests, a tenth of the batch and three rounds.
    quick = os.environ.get("OMNI_BENCH_QUICK") == "1"
    batch, rounds = (BATCH // 10, 3) if quick else (BATCH, ROUNDS)
    arm = config.device.arm
    p = arm.params
    rng = np.random.default_rng(0)
    q = np.array([0.1, 0.4, 0.6])
    F = np.array([0.5, -1.0, 0.25])
    x, J, tau = np.empty(3), np.empty((3, 3)), np.empty(3)

    tick_api = per_call_ns(lambda: kin.tick_into(q, F, p, x, J, tau), 20_000)
    tick_public = per_call_ns(lambda: (kin.forward(q, arm), kin.jacobian(q, arm), kin.joint_torques(q, F, arm)), 2_000)
    tick_numpy = per_call_ns(lambda: numpy_tick(q, F, arm), 2_000)
    Qs = rng.uniform(-1, 1, (100_000, 3))
    _jitted_caller(Qs[:10], F, p, x, J, tau)
    inside = median_s(lambda: _jitted_caller(Qs, F, p, x, J, tau)) / len(Qs) * 1e9

    Q = rng.uniform(-1.5, 1.5, (batch, 3))
    X, JB = np.empty((batch, 3)), np.empty((batch, 3, 3))
    t = side_by_side(lambda: kin._forward_jacobian_batch(Q, p, X, JB), lambda: numpy_forward_jacobian(Q, arm), rounds)
    wall_numba, cpu_numba, wall_numpy, cpu_numpy = batch / np.median(t, axis=0) / 1e6  # M configs/s
    # The ratio of each round's own pair, then the median: the pair saw the same load.
    ratio_wall, ratio_cpu = np.median(t[:, 2] / t[:, 0]), np.median(t[:, 3] / t[:, 1])
    return {
        "per_tick": {
            "what": "forward + jacobian + joint_torques on preallocated arrays, one call",
            "numba_from_python_ns": tick_api,
            "numba_inside_jitted_caller_ns": inside,
            "public_api_3_calls_ns": tick_public,
            "numpy_ns": tick_numpy,
            "numpy_over_numba_from_python": tick_numpy["median_ns"] / tick_api["median_ns"],
            "targets": {"from_python_ns_max": 2000, "inside_jitted_ns_max": 300},
        },
        "batch": {
            "what": f"forward + jacobian over {batch:,} configurations, one core, medians of {rounds} rounds "
            "timing numba and numpy back to back",
            "side_by_side": f"numba {wall_numba:.1f} M configs/s, numpy {wall_numpy:.2f} M configs/s, {ratio_wall:.2f}x "
            f"(the median of the rounds' ratios); CPU time: {cpu_numba:.1f}, {cpu_numpy:.2f}, {ratio_cpu:.2f}x",
            "numba_configs_per_s": wall_numba * 1e6,
            "numpy_configs_per_s": wall_numpy * 1e6,
            "numba_over_numpy": float(ratio_wall),
            "cpu_time": {
                "numba_configs_per_s": cpu_numba * 1e6,
                "numpy_configs_per_s": cpu_numpy * 1e6,
                "numba_over_numpy": float(ratio_cpu),
            },
            # Below ~0.9 the machine was busy: the wall figures then measure the load as much as the kernel.
            "numba_cpu_share": float(np.median(t[:, 1] / t[:, 0])),
            "target_configs_per_s_min": 25e6,
            "target_numba_over_numpy_min": 3.4,
        },
    }
