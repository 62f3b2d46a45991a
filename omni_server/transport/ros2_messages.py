"""The device's ROS 2 messages, one per tick, as CDR templates (``transport/cdr.py``): the
messages ``recording/ros2.py`` builds one at a time for a recording's display channels, in the
frames of a node's namespace (``<ns>/base``, ``<ns>/tip``, ``<ns>/proxy``; the paper's axes, m;
``recording/ros2.py Frames``).
Stamps are wall-clock time.
"""

from __future__ import annotations

import math

from ..recording.ros2 import JOINTS, Frames
from .cdr import Template

#: ROS 2 type of each message, by its name here.
TYPES = {
    "joint_states": "sensor_msgs/msg/JointState",
    "pose": "geometry_msgs/msg/PoseStamped",
    "wrench": "geometry_msgs/msg/WrenchStamped",
    "tf": "tf2_msgs/msg/TFMessage",
    "button": "omni_msgs/msg/OmniButtonEvent",
    "force_feedback": "geometry_msgs/msg/WrenchStamped",
    "omni_feedback": "omni_msgs/msg/OmniFeedback",
}

#: The ROS Omni drivers' own messages (omni_msgs, as Geomagic_Touch_ROS2 defines them).
OMNI_MSGS = {
    "omni_msgs/msg/OmniFeedback": "geometry_msgs/Vector3 force\ngeometry_msgs/Vector3 position\n",
    "omni_msgs/msg/OmniButtonEvent": "int32 grey_button\nint32 white_button\n",
}


def templates(frames: Frames) -> dict:
    """Each per-tick message's template, by its name in TYPES.

    - joint_states: the six joints; rad, rad/s and N m for the arm, the gimbal's angles where
      measured (NaN otherwise), its rates and efforts unknown (NaN);
    - pose: the tip (m) and the stylus orientation where measured, in the scene's frame;
    - wrench: the force sent to the device (N, the scene's axes), at the tip; the OMNI renders
      no torque;
    - tf: the scene's frame -> ``tip`` (with the stylus orientation) and -> ``proxy``; and ->
      ``base`` for a device placed by a base pose (its scene's frame is ``world`` then);
    - button: the stylus buttons as the ROS Omni drivers send them."""
    nan3 = (math.nan,) * 3
    tf = Template().length(2 if frames.place is None else 3)
    for child, field, rotation in ((frames.tip, "x", "orientation"), (frames.proxy, "proxy", None)):
        tf.stamp().string(frames.scene).string(child).record(field).quaternion(rotation)
    if frames.place is not None:  # where the base sits in the scene: turned about Y
        position, yaw = frames.place
        tf.stamp().string(frames.scene).string(frames.base).constant(*position).constant(0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2))
    return {
        "joint_states": (Template().stamp().string("").strings(JOINTS).length(6).record("q").record("gimbal")
                         .length(6).record("qdot").constant(*nan3).length(6).record("tau").constant(*nan3).build()),
        "pose": Template().stamp().string(frames.scene).record("x").quaternion("orientation").build(),
        "wrench": Template().stamp().string(frames.scene).record("force").constant(0.0, 0.0, 0.0).build(),
        "tf": tf.build(),
        "button": Template().buttons().build(),
    }  # fmt: skip
