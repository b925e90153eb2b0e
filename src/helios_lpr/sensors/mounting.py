"""Where the simulated sensors sit on the vehicle: the HeLiPR extrinsics T_I<-S (SENSORS.md 6).

The common frame I of the HeLiPR toolbox is x forward, y left, z up (the Ouster and Avia rotations
are near identity); the table itself lives in `sensors/extrinsics.py`. The simulator puts I
`I_FRAME_HEIGHT_M` above the ground so the Ouster sits at ~1.9 m on the roof, the Velodyne behind it
and the forward-facing Avia/Aeva at the front of the roof rack.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors.extrinsics import HELIPR_SENSORS, common_from_sensor

I_FRAME_HEIGHT_M = 1.6  # ground -> frame I (not in the toolbox; chosen so the Ouster is ~1.9 m up)

# Sensors that are not on the HeLiPR car (MulRan OS1, KITTI HDL-64E): where the Ouster is, level.
_ROOF_CENTRE_M = np.array([-0.4170, 0.0, 0.13])


def mounting_pose(sensor: str) -> np.ndarray:
    """4x4 pose of `sensor` in the vehicle frame V (frame I lifted by I_FRAME_HEIGHT_M; ground at
    z = 0)."""
    if sensor in HELIPR_SENSORS:
        pose = common_from_sensor(sensor)
    else:
        pose = np.eye(4)
        pose[:3, 3] = _ROOF_CENTRE_M
    pose[2, 3] += I_FRAME_HEIGHT_M
    return pose
