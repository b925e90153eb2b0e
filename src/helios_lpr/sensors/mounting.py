"""Where the simulated sensors sit on the vehicle: the HeLiPR extrinsics T_I<-S (SENSORS.md 6).

The common frame I of the HeLiPR toolbox is x forward, y left, z up (the Ouster and Avia rotations
are
near identity). `sensors/extrinsics.py` (IO area) is the home of the table; until it is there the
values are
read from SENSORS.md 6 here. The simulator puts I `I_FRAME_HEIGHT_M` above the ground so the Ouster
sits at
~1.9 m on the roof, the Velodyne behind it and the forward-facing Avia/Aeva at the front of the roof
rack.
"""

from __future__ import annotations

import numpy as np

I_FRAME_HEIGHT_M = 1.6  # ground -> frame I (not in the toolbox; chosen so the Ouster is ~1.9 m up)

# R (row-major) and t (m) of T_I<-S, SENSORS.md 6.
_HELIPR_EXTRINSICS: dict[str, tuple[tuple[float, ...], tuple[float, float, float]]] = {
    "Avia": (
        (
            0.999260,
            0.038388,
            0.002284,
            -0.038398,
            0.999253,
            0.004357,
            -0.002115,
            -0.004441,
            0.999988,
        ),
        (0.2054, -0.3528, 0.0706),
    ),
    "Aeva": (
        (
            0.998593,
            0.047143,
            -0.024264,
            -0.047619,
            0.998677,
            -0.019428,
            0.023316,
            0.020556,
            0.999517,
        ),
        (0.1337, 0.3557, 0.2219),
    ),
    "Ouster": (
        (
            0.999715,
            0.022345,
            -0.008345,
            -0.022451,
            0.999665,
            -0.012907,
            0.008054,
            0.013091,
            0.999882,
        ),
        (-0.4170, -0.0030, 0.2996),
    ),
    "Velodyne": (
        (
            0.999996,
            0.000774,
            -0.002807,
            -0.000826,
            0.999827,
            -0.018597,
            0.002792,
            0.018599,
            0.999823,
        ),
        (-1.3720, 0.0668, 0.0297),
    ),
}
# Sensors that are not on the HeLiPR car: mounted where the Ouster is, level (MulRan OS1, KITTI
# HDL-64E).
_ROOF_CENTRE = ((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), (-0.4170, 0.0, 0.13))


def _orthonormalise(rotation: np.ndarray) -> np.ndarray:
    # The printed table has 6 decimals; project onto SO(3) so poses stay rigid.
    u, _, vt = np.linalg.svd(rotation)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def mounting_pose(sensor: str) -> np.ndarray:
    """4x4 pose of `sensor` in the vehicle frame V (frame I lifted by I_FRAME_HEIGHT_M; ground at z
    = 0)."""
    rows, t = _HELIPR_EXTRINSICS.get(sensor, _ROOF_CENTRE)
    pose = np.eye(4)
    pose[:3, :3] = _orthonormalise(np.array(rows, dtype=np.float64).reshape(3, 3))
    pose[:3, 3] = np.array(t) + np.array([0.0, 0.0, I_FRAME_HEIGHT_M])
    return pose
