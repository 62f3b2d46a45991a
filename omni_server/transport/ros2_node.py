"""The device as a node on a ROS 2 graph, over rmw_zenoh (``rmw.py``), with no ROS installed here.

A sink (``sinks.SINKS["ros2"]``) with a zenoh session of its own, a peer of the rmw_zenoh router
(``[ros2] router``), as rmw_zenoh's own nodes are. Every tick it publishes, in standard types:

| topic | type | rate |
|---|---|---|
| ``<ns>/joint_states`` | sensor_msgs/msg/JointState | every tick |
| ``<ns>/pose`` | geometry_msgs/msg/PoseStamped | every tick |
| ``<ns>/wrench`` | geometry_msgs/msg/WrenchStamped (the force sent) | every tick |
| ``<ns>/button`` | omni_msgs/msg/OmniButtonEvent (the ROS Omni drivers' type) | on change |
| ``/tf`` | tf2_msgs/msg/TFMessage (base -> tip, base -> proxy) | ``[ros2] tf_hz`` |

and takes a force on ``<ns>/force_feedback``, a geometry_msgs/msg/WrenchStamped (N, in the base
frame) or the drivers' omni_msgs/msg/OmniFeedback: a remote force like the zenoh bridge's, taken
only with ``[control] allow_remote``, bounded by the safety kernel, lasting ``[ros2] force_ttl_s``
unless a new one comes (a ROS message carries no lifetime).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from ..config import ConfigError, Ros2Config
from ..recording.display import place
from ..rendering.safety import SP
from . import rmw, wire
from .bridge import changed_at
from .cdr import Messages
from .refusals import Refusals
from .ros2_messages import OMNI_MSGS, TYPES, Frames, templates
from .session import zenoh_reason

#: Published every tick, in one fill; /tf and the button have their own.
EVERY_TICK = ("joint_states", "pose", "wrench")
#: Each topic's name under the node's namespace (``/tf`` is the graph's).
TOPIC = {"joint_states": "joint_states", "pose": "pose", "wrench": "wrench", "button": "button", "tf": "/tf",
         "force_feedback": "force_feedback", "omni_feedback": "force_feedback"}  # fmt: skip
#: QoS as the ROS Omni drivers and tf2 declare theirs: reliable, volatile, keep last n.
DEPTH = {"joint_states": 1, "pose": 1, "wrench": 1, "button": 100, "tf": 100, "force_feedback": 1, "omni_feedback": 1}


def typestore():
    """Jazzy's message types, and omni_msgs'."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for name, text in OMNI_MSGS.items():
        store.register(get_types_from_msg(text, name))
    return store


def domain_id(rc: Ros2Config) -> int:
    """``[ros2] domain_id``, or the environment's ROS_DOMAIN_ID (0 where unset)."""
    if rc.domain_id >= 0:
        return rc.domain_id
    said = os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"
    if not said.isdigit() or int(said) > 232:
        raise ConfigError("ROS_DOMAIN_ID", "ros2.domain_id", f"the environment's ROS_DOMAIN_ID must be 0-232, got {said!r}")
    return int(said)


def session_config(rc: Ros2Config) -> zenoh.Config:
    """As rmw_zenoh's own node sessions: a peer that joins the router, listens on loopback only
    (for the peers the router tells it of), and scouts nothing by multicast."""
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("connect/endpoints", [rc.router]), ("listen/endpoints", ["tcp/127.0.0.1:0"]),
                       ("scouting/multicast/enabled", False), ("transport/shared_memory/enabled", False)):  # fmt: skip
        conf.insert_json5(key, json.dumps(value))
    return conf


class Ros2Node:
    """The node of ``host`` (a ``Server``, or a replay's ``Playback``): its publishers fed with
    batches of tick records on a Feeder's thread, its force subscriptions served on zenoh's."""

    component = "ros2"

    def __init__(self, host, rc: Ros2Config, *, replay: bool = False):
        self.host, self.rc = host, rc
        self.feeder = None  # the server's Feeder sets itself here
        domain = domain_id(rc)
        try:
            self.session = zenoh.open(session_config(rc))
        except zenoh.ZError as e:
            raise ConfigError("config", "ros2.router", f"zenoh could not open a session for ROS 2: {zenoh_reason(e)}") from None
        if not self._router_answers(rc.router_wait_s):
            self.session.close()
            raise ConfigError("config", "ros2.router", f"no zenoh router answers at {rc.router} within {rc.router_wait_s:g} s: "
                              "start one (ros2 run rmw_zenoh_cpp rmw_zenohd), or point ros2.router at yours")  # fmt: skip
        namespace = rc.namespace or f"/{host.config.zenoh.device}"
        self.node = rmw.Node(domain, str(self.session.info.zid()), namespace, rc.node)
        self.store = typestore()
        # One device at the scene's origin: its base is the scene's frame. Placed, or one of
        # several, it hangs from ``world``, as in a recording.
        self.frames = Frames(namespace, place(host.config, host.several))
        made = templates(self.frames)
        self.messages = Messages({name: made[name] for name in EVERY_TICK})
        self.tf, self.button = Messages({"tf": made["tf"]}), Messages({"button": made["button"]})
        self._slices = [(name, *self.messages.slices[name]) for name in EVERY_TICK]
        self.refusals = Refusals(host)
        self.endpoints: dict[str, dict] = {}
        for i, name in enumerate(TYPES, start=1):
            kind = rmw.SUBSCRIPTION if name in ("force_feedback", "omni_feedback") else rmw.PUBLISHER
            if kind == rmw.SUBSCRIPTION and replay:
                continue  # a replay takes no commands
            topic, typename = self.node.topic(TOPIC[name]), TYPES[name]
            type_hash = self.store.hash_rihs01(typename)
            token = self.node.endpoint_token(i, kind, topic, typename, type_hash, rmw.Qos(depth=DEPTH[name]))
            self.endpoints[name] = {"kind": kind, "topic": topic, "type": typename, "token": token, "gid": rmw.gid(token),
                                    "key": rmw.data_key(domain, topic, typename, type_hash), "sequence": 0}  # fmt: skip
        # BLOCK, as the zenoh bridge's: a subscriber that keeps up gets every tick; one that
        # cannot holds up this feeder's thread only, and what it misses of the ring is counted.
        self.pubs = {name: self.session.declare_publisher(e["key"], express=True, congestion_control=zenoh.CongestionControl.BLOCK)
                     for name, e in self.endpoints.items() if e["kind"] == rmw.PUBLISHER}  # fmt: skip
        self._declared: list = []
        self._last_buttons: int | None = None
        self._next_tf_ns = 0

    def _router_answers(self, wait_s: float) -> bool:
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if list(self.session.info.routers_zid()):
                return True
            time.sleep(0.02)
        return False

    def start(self) -> None:
        """On the graph: the node's token and each endpoint's, then the force subscriptions."""
        s = self.session
        self._declared = [s.liveliness().declare_token(self.node.token())]
        self._declared += [s.liveliness().declare_token(e["token"]) for e in self.endpoints.values()]
        for name in ("force_feedback", "omni_feedback"):
            if name in self.endpoints:
                self._declared.append(s.declare_subscriber(self.endpoints[name]["key"], lambda sample, n=name: self._on_force(sample, n)))

    def close(self) -> None:
        for d in self._declared:
            d.undeclare()
        self._declared = []
        self.session.close()

    # -- publishing (on the feeder's thread) ---------------------------------------------------

    def _put(self, name: str, payload: bytes, wall_ns: int) -> None:
        e = self.endpoints[name]
        e["sequence"] += 1  # rmw_zenoh counts from 1
        self.pubs[name].put(payload, attachment=rmw.attachment(e["sequence"], wall_ns, e["gid"]))

    def __call__(self, batch: np.ndarray) -> None:
        wall = batch["t_ns"] + self.host.clock_offset_ns
        rows = self.messages.rows(batch, wall)
        for i in range(len(batch)):
            raw, t = rows[i].tobytes(), int(wall[i])
            for name, a, b in self._slices:
                self._put(name, raw[a:b], t)
        self._changes(batch, wall)

    def _changes(self, batch: np.ndarray, wall: np.ndarray) -> None:
        """The buttons when they change, and /tf at its rate."""
        changed = changed_at(batch["buttons"], self._last_buttons)
        if len(changed):
            for i, raw in zip(changed, self.button.rows(batch[changed], wall[changed])):
                self._put("button", raw.tobytes(), int(wall[i]))
        self._last_buttons = int(batch["buttons"][-1])
        due = np.flatnonzero(wall >= self._next_tf_ns)
        if len(due):
            i = due[-1]
            self._put("tf", self.tf.rows(batch[i : i + 1], wall[i : i + 1])[0].tobytes(), int(wall[i]))
            self._next_tf_ns = int(wall[i]) + int(1e9 / self.rc.tf_hz)

    # -- forces (on zenoh's threads) -----------------------------------------------------------

    def _on_force(self, sample, name: str) -> None:
        try:
            self.host.apply_force(self._force(sample.payload, name), self.rc.force_ttl_s)
        except Exception as e:
            self.refusals.refuse(f"{self.endpoints[name]['topic']} ({self.endpoints[name]['type']})", e)

    def _force(self, payload, name: str) -> np.ndarray:
        """The force (3,) N of a WrenchStamped in the scene's frame (the base's, for a device at
        the scene's origin), or an OmniFeedback."""
        if not self.host.config.control.allow_remote:
            raise wire.WireError("remote control is disabled ([control] allow_remote = false)")
        if (size := len(payload)) > (limit := wire.MAX_BYTES["force_feedback"]):
            raise wire.WireError(f"a payload of {size} bytes exceeds the limit of {limit} bytes")
        typename = self.endpoints[name]["type"]
        try:
            msg = self.store.deserialize_cdr(bytes(payload), typename)
        except Exception as e:  # whatever rosbags makes of bytes that are not the message
            raise wire.WireError(f"not a {typename} in CDR ({type(e).__name__})") from None
        if name == "force_feedback":
            frame = msg.header.frame_id
            if frame not in ("", self.frames.scene):
                raise wire.WireError(f"a force is taken in the frame {self.frames.scene!r} only, got {frame!r}")
            vector = msg.wrench.force
        else:
            vector = msg.force
        force = np.array([vector.x, vector.y, vector.z], dtype=float)
        return wire.checked_force(force, float(self.host.safety[SP.max_force]))
