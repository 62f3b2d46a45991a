"""``omni-server bench ros2``: the ROS 2 node's figures, side by side in one run.

- **build**: the cost of one JointState, PoseStamped and WrenchStamped from a tick record, the CDR
  templates (``transport/cdr.py``: one tick a batch, as a Feeder hands them over) against rosbags'
  generic serializer (``recording/ros2.py``'s builders, then ``serialize_cdr``); the median of
  rounds alternated between the two.
- **latency**: a server publishing both its own state and the ROS 2 joint states, on a zenoh
  router standing in for rmw_zenohd; a subscriber in another process, off the servo's CPU, times
  each on arrival. The state's latency is its CLOCK_MONOTONIC minus the tick's start; the joint
  states', its wall clock minus their stamp (the tick's start on the wall clock). Taken after the
  first second of each block.
- **delivery**: the joint states received against the ticks run, and the gaps in their
  sequence numbers.
- **servo**: missed deadlines and the period error's p99 in blocks with the ROS 2 node and
  without it, alternated.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..config import Config
from ..recording import ros2 as display
from ..server import Server
from ..servo.clock import missed_deadlines
from ..servo.record import TICK_DTYPE
from ..transport.bridge import ZenohBridge
from ..transport.cdr import Messages
from ..transport.ros2_messages import Frames, templates
from ..transport.ros2_node import TYPES, Ros2Node
from ..transport.session import keys
from .zenoh import STARTUP_S, UNTIL_QUIET, _port, client_cpus, percentiles_us

ROUTER = textwrap.dedent(
    """
    import json, sys, time, zenoh
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
    c.insert_json5("scouting/multicast/enabled", "false")
    s = zenoh.open(c)
    print("up", flush=True)
    sys.stdin.read()
    """
)

#: Times the state (native) and the joint states (ROS 2) on arrival; writes them to argv[4].
SUBSCRIBER = UNTIL_QUIET + textwrap.dedent(
    """
    import json, os, struct, sys, time, numpy as np, zenoh
    os.sched_setaffinity(0, {int(c) for c in sys.argv[5].split(",")})  # before zenoh makes its threads
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    c.insert_json5("scouting/multicast/enabled", "false")
    state, joints = [], []
    def on_state(sample):
        now = time.monotonic_ns()
        state.append((now, *struct.unpack_from("<qq", bytes(sample.payload), 8)))
    def on_joints(sample):
        now = time.time_ns()
        raw = bytes(sample.payload)
        sec, nanosec = struct.unpack_from("<iI", raw, 4)
        joints.append((now, sec * 1_000_000_000 + nanosec, struct.unpack_from("<q", bytes(sample.attachment), 0)[0]))
    with zenoh.open(c) as s:
        subs = [s.declare_subscriber(sys.argv[2], on_state), s.declare_subscriber(sys.argv[3], on_joints)]
        print("ready", flush=True)
        until_quiet(state)
    a, j = (np.array(x, dtype=np.int64).reshape(-1, 3) for x in (state, joints))
    np.savez(sys.argv[4], ticks=a[:, 1], latency_ns=a[:, 0] - a[:, 2], joint_latency_ns=j[:, 0] - j[:, 1], joint_sequence=j[:, 2])
    """
)


def build_costs(rounds: int = 5, n: int = 2000) -> dict:
    """us per message, one record a call: templates against rosbags, alternated round by round."""
    rng = np.random.default_rng(0)
    rec = np.zeros(1, dtype=TICK_DTYPE)
    for f in ("q", "qdot", "tau", "x", "force", "proxy", "gimbal", "orientation"):
        rec[f] = rng.normal(size=rec[f].shape)
    wall = np.array([time.time_ns()])
    frames = Frames("/omni0")
    made = templates(frames)
    builders = {"joint_states": display.joint_states, "pose": display.pose, "wrench": display.wrench}
    out = {}
    for name, build in builders.items():
        one = Messages({name: made[name]})
        a, b = one.slices[name]
        times = {"template_us": [], "rosbags_us": []}
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(n):
                one.rows(rec, wall)[0].tobytes()[a:b]
            times["template_us"].append((time.perf_counter() - t0) / n * 1e6)
            t0 = time.perf_counter()
            for _ in range(n):
                display.serialize(build(int(wall[0]), rec[0]))
            times["rosbags_us"].append((time.perf_counter() - t0) / n * 1e6)
        med = {k: float(np.median(v)) for k, v in times.items()}
        out[TYPES[name]] = med | {"rosbags_over_template": med["rosbags_us"] / med["template_us"]}
    return out


def _block(config: Config, seconds: float, tmp: Path, with_ros2: bool, router: str) -> dict:
    """One run of ``seconds`` with the native bridge and, if ``with_ros2``, the ROS 2 node."""
    # With the node, the server's own session joins the router too, as beside rmw_zenohd (sinks.beside_ros2):
    # the state and the joint states take the same path to the subscriber.
    native = router if with_ros2 else f"tcp/127.0.0.1:{_port()}"
    zc = replace(config.zenoh, listen=(), connect=(router,)) if with_ros2 else replace(config.zenoh, listen=(native,))
    cfg = replace(config, zenoh=zc, ros2=replace(config.ros2, enabled=with_ros2, router=router))
    errors, ticks = [], []
    server = Server(cfg, sinks=[lambda b: (errors.append(b["period_error_ns"].copy()), ticks.append(b["tick"].copy()))])
    server.attach(ZenohBridge(server, cfg.zenoh))
    node = None
    if with_ros2:
        node = Ros2Node(server, cfg.ros2)
        server.attach(node)
    out = tmp / f"block-{with_ros2}.npz"
    joint_key = node.endpoints["joint_states"]["key"] if node else "0/none"
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, native, keys(cfg.zenoh)["state"], joint_key, str(out),
                            client_cpus(config, roaming=False)], stdout=subprocess.PIPE, text=True)  # fmt: skip
    sub.stdout.readline()
    time.sleep(1.0)  # let the subscriptions reach the server
    server.start(duration_s=seconds)
    server.wait(seconds + 30)
    summary = server.stop()
    sub.wait(timeout=60)
    got = np.load(out)
    err = np.concatenate(errors)
    keep = got["ticks"] >= STARTUP_S * config.servo.rate_hz
    block = {"ticks": summary["ticks"], "missed_deadlines": missed_deadlines(err, server.period_ns),
             "period_error_p99_us": float(np.percentile(np.abs(err), 99)) / 1e3,
             "state_latency_us": percentiles_us(got["latency_ns"][keep])}  # fmt: skip
    if with_ros2:
        seq = got["joint_sequence"]
        skip = int(STARTUP_S * config.servo.rate_hz)
        block |= {"joint_states_received": int(len(seq)), "joint_states_sequence_gaps": int(np.count_nonzero(np.diff(seq) != 1)),
                  "joint_states_latency_us": percentiles_us(got["joint_latency_ns"][skip:])}  # fmt: skip
    return block


def run(config: Config, args) -> dict:
    seconds = float(getattr(args, "seconds", None) or 10.0)
    result = {"build": build_costs()}
    with tempfile.TemporaryDirectory() as tmp:
        router = f"tcp/127.0.0.1:{_port()}"
        proc = subprocess.Popen([sys.executable, "-c", ROUTER, router], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            proc.stdout.readline()
            blocks = [_block(config, seconds, Path(tmp), with_ros2, router) for with_ros2 in (False, True, False, True)]
        finally:
            proc.kill()
    on, off = [b for b in blocks if "joint_states_received" in b], [b for b in blocks if "joint_states_received" not in b]
    ratio = [(b["joint_states_latency_us"]["p50"] / b["state_latency_us"]["p50"], b["joint_states_latency_us"]["p99"] / b["state_latency_us"]["p99"])
             for b in on]  # fmt: skip
    result |= {"blocks": blocks, "latency_ratio_p50": [r[0] for r in ratio], "latency_ratio_p99": [r[1] for r in ratio],
               "servo_missed_on_off": [[b["missed_deadlines"] for b in on], [b["missed_deadlines"] for b in off]],
               "servo_p99_us_on_off": [[b["period_error_p99_us"] for b in on], [b["period_error_p99_us"] for b in off]],
               "targets": {"build_us_each": 5.0, "latency_p50_ratio": 1.5, "latency_p99_ratio": 2.0}}  # fmt: skip
    return result
