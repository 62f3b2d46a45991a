"""The arm's geometry and joint limits (the seed paper's Fig. 1), apart from the kernels that
use it (kinematics.py): a configuration that names an arm loads no compiler."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Arm:
    """Geometry and joint limits of the 3-DOF positioning arm.

    Lengths in metres (paper Fig. 1): L1 upper arm, L2 forearm, L3 and A the offsets of the base
    frame, L4 = L1 + A. Limits in radians: ``waist`` bounds theta1, ``shoulder`` theta2 and
    ``elbow`` the relative angle theta3 - theta2.
    """

    L1: float = 0.135
    L2: float = 0.135
    L3: float = 0.025
    A: float = 0.035
    waist: tuple[float, float] = (-0.98, 0.98)
    shoulder: tuple[float, float] = (0.0, 1.75)
    elbow: tuple[float, float] = (-0.81, 1.25)
    params: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # The kernels' flat vector, in kinematics.ARM_PARAMS's order (tests/test_kinematics.py).
        p = np.array(
            [self.L1, self.L2, self.L3, self.A, *self.waist, *self.shoulder, *self.elbow],
            dtype=np.float64,
        )
        p.setflags(write=False)
        object.__setattr__(self, "params", p)

    @property
    def L4(self) -> float:
        return self.L1 + self.A


#: The paper's PHANToM OMNI.
OMNI = Arm()
