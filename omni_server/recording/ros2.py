"""The recording's display channels as ROS 2 messages, built and serialized to CDR with the
rosbags Humble type store, so that a recording is a ROS 2 bag (MCAP profile ``ros2``): Foxglove
draws it natively and ``ros2 bag play`` publishes it.

Frames (``Frames``): ``base`` is the device frame of the paper (m); ``tip`` and ``proxy`` hang
from the scene's frame, which is ``base`` for one device. Several devices name theirs under their
names (``left/base``) and hang them all from ``world``, the scene's frame, each base where its
pose puts it.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from rosbags.typesys import Stores, get_typestore

from .. import kinematics

STORE = get_typestore(Stores.ROS2_HUMBLE)
T = STORE.types

BASE = "base"
#: The scene's frame, when it is not the one device's base.
WORLD = "world"
#: As the ROS Omni drivers name them: the three arm joints, then the stylus gimbal.
JOINTS = ("waist", "shoulder", "elbow", "yaw", "pitch", "roll")
#: Force arrow length per newton (m/N): the 3.3 N limit draws 33 mm.
ARROW_M_PER_N = 0.01
PROXY_DIAMETER = 0.004  # m
TIP_DIAMETER = 0.003  # m
#: The stylus as drawn (m): a drawing length, not the pen's.
STYLUS_M = 0.1
LINK_WIDTH = 0.006  # m
LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}  # rcl_interfaces/msg/Log

#: Channel -> (topic, or a suffix under /<device>/, ROS 2 type).
CHANNELS = {
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "joint_states": ("joint_states", "sensor_msgs/msg/JointState"),
    "pose": ("pose", "geometry_msgs/msg/PoseStamped"),
    "wrench": ("wrench", "geometry_msgs/msg/WrenchStamped"),
    "haptics": ("haptics", "visualization_msgs/msg/MarkerArray"),
    "scene": ("scene", "visualization_msgs/msg/MarkerArray"),
    "log": ("/rosout", "rcl_interfaces/msg/Log"),
}


class Frames:
    """The frame names of a device named ``ns`` (``/left`` -> ``left/base``, ``left/tip``,
    ``left/proxy``; no name: ``base``, ...) and ``scene``, the frame its tip and proxy positions
    are in: its base, or ``world`` with ``place`` (position m, yaw rad about Y), its base's pose
    in it."""

    def __init__(self, ns: str = "", place: tuple | None = None):
        prefix = ns.strip("/")
        self.base, self.tip, self.proxy = (f"{prefix}/{name}" if prefix else name for name in ("base", "tip", "proxy"))
        self.place = place
        self.scene = self.base if place is None else WORLD


def topic(channel: str, device: str) -> str:
    name = CHANNELS[channel][0]
    return name if name.startswith("/") else f"/{device}/{name}"


@functools.cache
def schema(typename: str) -> bytes:
    """The message definition, its dependencies after it, as ROS 2 tools write them."""
    return STORE.generate_msgdef(typename, ros_version=2)[0].encode()


def serialize(msg) -> bytes:
    return bytes(STORE.serialize_cdr(msg, msg.__msgtype__))


def _time(t_ns: int, kind: str = "Time"):
    """A builtin_interfaces Time (or Duration) of ``t_ns``."""
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return T[f"builtin_interfaces/msg/{kind}"](sec=sec, nanosec=nanosec)


def _header(t_ns: int, frame: str = BASE):
    return T["std_msgs/msg/Header"](stamp=_time(t_ns), frame_id=frame)


def _vector(v, kind: str = "Vector3"):
    return T[f"geometry_msgs/msg/{kind}"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(wxyz=(1.0, 0.0, 0.0, 0.0)):
    w, x, y, z = (float(c) for c in wxyz)
    return T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _orientation(rec):
    """The stylus orientation where the driver measures it, else none (identity)."""
    q = np.asarray(rec["orientation"], dtype=float)
    return _quaternion(q) if np.isfinite(q).all() else _quaternion()


def frame_transforms(t_ns: int, rec, frames: Frames = Frames()):
    """The scene's frame -> ``tip`` (with the stylus orientation) and -> ``proxy`` at one tick;
    and -> ``base``, where the device is placed in a scene of several."""
    TS, TF = T["geometry_msgs/msg/TransformStamped"], T["geometry_msgs/msg/Transform"]
    transforms = [TS(header=_header(t_ns, frames.scene), child_frame_id=child, transform=TF(translation=_vector(rec[field]), rotation=rotation))
                  for child, field, rotation in ((frames.tip, "x", _orientation(rec)), (frames.proxy, "proxy", _quaternion()))]  # fmt: skip
    if frames.place is not None:
        position, yaw = frames.place
        turn = (math.cos(yaw / 2), 0.0, math.sin(yaw / 2), 0.0)  # about Y
        transforms.append(TS(header=_header(t_ns, frames.scene), child_frame_id=frames.base,
                             transform=TF(translation=_vector(position), rotation=_quaternion(turn))))  # fmt: skip
    return T["tf2_msgs/msg/TFMessage"](transforms=transforms)


def joint_states(t_ns: int, rec):
    """The six joints: rad, rad/s and N m for the arm; the gimbal's angles where measured (NaN
    otherwise), its rates and efforts unknown (NaN)."""
    nan3 = np.full(3, np.nan)
    return T["sensor_msgs/msg/JointState"](header=_header(t_ns, ""), name=list(JOINTS),
                                           position=np.concatenate([rec["q"], rec["gimbal"]]).astype(float),
                                           velocity=np.concatenate([rec["qdot"], nan3]), effort=np.concatenate([rec["tau"], nan3]))  # fmt: skip


def pose(t_ns: int, rec, frames: Frames = Frames()):
    return T["geometry_msgs/msg/PoseStamped"](header=_header(t_ns, frames.scene), pose=T["geometry_msgs/msg/Pose"](
        position=_vector(rec["x"], "Point"), orientation=_orientation(rec)))  # fmt: skip


def wrench(t_ns: int, rec, frames: Frames = Frames()):
    """The force sent to the device, at the tip (the OMNI renders no torque)."""
    return T["geometry_msgs/msg/WrenchStamped"](header=_header(t_ns, frames.tip), wrench=T["geometry_msgs/msg/Wrench"](
        force=_vector(rec["force"]), torque=_vector((0.0, 0.0, 0.0))))  # fmt: skip


def _marker(t_ns: int, ns: str, kind: int, *, points=(), position=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0), color=(1.0, 1.0, 1.0, 1.0),
            lifetime_ns: int = 0, action: int = 0, ident: int = 0, frame: str = BASE):  # fmt: skip
    M = T["visualization_msgs/msg/Marker"]
    return M(header=_header(t_ns, frame), ns=ns, id=ident, type=kind, action=action,
             pose=T["geometry_msgs/msg/Pose"](position=_vector(position, "Point"), orientation=_quaternion()),
             scale=_vector(scale), color=T["std_msgs/msg/ColorRGBA"](*map(float, color)),
             lifetime=_time(lifetime_ns, "Duration"),
             frame_locked=False, points=[_vector(p, "Point") for p in points], colors=[], texture_resource="",
             texture=T["sensor_msgs/msg/CompressedImage"](header=_header(t_ns), format="", data=np.zeros(0, dtype=np.uint8)),
             uv_coordinates=[], text="", mesh_resource="",
             mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
             mesh_use_embedded_materials=False)  # fmt: skip


def arm_outline(rec, arm: kinematics.Arm) -> np.ndarray:
    """(5, 3) m: the arm's joints (``kinematics.arm_points``: turret foot, shoulder, elbow, tip)
    and the stylus's end along its axis, the orientation's z (toward the user at the identity,
    as drawn where the driver measures no orientation)."""
    q = np.asarray(rec["orientation"], dtype=float)
    w, x, y, z = q if np.isfinite(q).all() else (1.0, 0.0, 0.0, 0.0)
    axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    points = kinematics.arm_points(rec["q"], arm)
    return np.vstack([points, points[3] + STYLUS_M * axis / np.linalg.norm(axis)])


def haptics(t_ns: int, rec, lifetime_ns: int, arm: kinematics.Arm, frames: Frames = Frames()):
    """The arm and stylus (in the device's base frame), the tip and proxy spheres and, when a
    force is rendered, the force arrow from the tip (in the scene's), each living until the next
    update."""
    M = T["visualization_msgs/msg/Marker"]
    d, e, scene = PROXY_DIAMETER, TIP_DIAMETER, frames.scene
    markers = [_marker(t_ns, "arm", M.LINE_STRIP, points=arm_outline(rec, arm), scale=(LINK_WIDTH, 0.0, 0.0), color=(0.75, 0.75, 0.8, 1.0),
                       lifetime_ns=lifetime_ns, frame=frames.base),
               _marker(t_ns, "tip", M.SPHERE, position=rec["x"], scale=(e, e, e), color=(1.0, 0.85, 0.2, 1.0), lifetime_ns=lifetime_ns, frame=scene),
               _marker(t_ns, "proxy", M.SPHERE, position=rec["proxy"], scale=(d, d, d), color=(0.2, 0.6, 1.0, 1.0), lifetime_ns=lifetime_ns,
                       frame=scene)]  # fmt: skip
    force = np.asarray(rec["force"], dtype=float)
    if np.linalg.norm(force) > 1e-6:
        tip = np.asarray(rec["x"], dtype=float)
        markers.append(_marker(t_ns, "force", M.ARROW, points=(tip, tip + force * ARROW_M_PER_N), scale=(0.001, 0.003, 0.01),
                               color=(1.0, 0.3, 0.1, 1.0), lifetime_ns=lifetime_ns, frame=scene))  # fmt: skip
    return T["visualization_msgs/msg/MarkerArray"](markers=markers)


def scene_meshes(t_ns: int, scene, frame: str = BASE) -> bytes:
    """Every object of ``scene`` as a triangle list in ``frame`` (the scene's), kept until the next scene replaces them (the
    array starts by deleting what was there), serialized.

    rosbags builds and serializes a Point at a time: 14 s of GIL for a 330k-triangle scene, which
    stalled every publisher. So each marker is serialized with one placeholder point, which then
    gives way to the object's vertices as one array. CDR aligns a point to 8 bytes and a point is
    24, so what follows the points keeps its alignment and its bytes."""
    M = T["visualization_msgs/msg/Marker"]
    markers, points = [_marker(t_ns, "", M.ARROW, action=M.DELETEALL, frame=frame)], []
    for i, obj in enumerate(scene.objects):
        v, f = np.asarray(obj.mesh.vertices, dtype="<f8"), np.asarray(obj.mesh.faces, dtype=np.int64)
        grey = 0.45 + 0.4 * (i % 3) / 2
        markers.append(_marker(t_ns, f"object/{obj.name}", M.TRIANGLE_LIST, points=[(*_PLACEHOLDER, i)], color=(grey, grey, 0.5, 0.6),
                               ident=i, frame=frame))  # fmt: skip
        points.append(v[f].reshape(-1, 3))
    cdr = serialize(T["visualization_msgs/msg/MarkerArray"](markers=markers))
    pieces, at = [], 0
    for i, p in enumerate(points):
        first = cdr.index(np.array(_PLACEHOLDER + (i,), dtype="<f8").tobytes(), at)
        count = first - 4 if cdr[first - 4 : first] == b"\x01\x00\x00\x00" else first - 8  # 4 bytes of padding, or none
        pieces += [cdr[at:count], np.uint32(len(p)).astype("<u4").tobytes(), cdr[count + 4 : first], p.tobytes()]
        at = first + 24
    return b"".join(pieces) + cdr[at:]


#: The first two coordinates of each marker's placeholder point: values no scene has.
_PLACEHOLDER = (-1.2345678901234567e300, 9.876543210987654e-300)

def log(t_ns: int, level: str, message: str):
    return T["rcl_interfaces/msg/Log"](stamp=_time(t_ns), level=LEVELS[level], name="omni_server", msg=message, file="", function="", line=0)
