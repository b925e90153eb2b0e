"""HeLiPR extrinsics (SENSORS.md section 6, from the toolbox's ``python/transformINStoLiDAR.py``).

``T_I<-S`` maps points of sensor S into the common frame I (``p_I = R p_S + t``, metres); ``T_N<-I``
maps the common frame into the INS navigation frame (about a +90 deg yaw). The rotations are printed
to six decimals, so they are re-orthonormalised (nearest rotation) when the matrices are built.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.geometry import invert_pose, make_pose

# Rows of R (row-major 3x3), then t in metres.
_TABLE: dict[str, tuple[tuple[float, ...], tuple[float, float, float]]] = {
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
_NAV_FROM_COMMON = (
    (0.011018, -0.999761, -0.018921, 0.999915, 0.010884, 0.007160, -0.006952, -0.018999, 0.999796),
    (-0.01364, 0.16368, -0.00743),
)

HELIPR_SENSORS: tuple[str, ...] = tuple(_TABLE)


def _nearest_rotation(rows: tuple[float, ...]) -> np.ndarray:
    u, _, vt = np.linalg.svd(np.asarray(rows, dtype=np.float64).reshape(3, 3))
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:  # never for this table; guards a reflection
        u[:, -1] *= -1
        rotation = u @ vt
    return rotation


def common_from_sensor(sensor: str) -> np.ndarray:
    """4x4 ``T_I<-S`` of a HeLiPR sensor (``Aeva``, ``Avia``, ``Ouster``, ``Velodyne``)."""
    if sensor not in _TABLE:
        raise ValueError(f"no HeLiPR extrinsic for sensor {sensor!r}; known: {', '.join(_TABLE)}")
    rows, translation = _TABLE[sensor]
    return make_pose(_nearest_rotation(rows), np.asarray(translation))


def nav_from_common() -> np.ndarray:
    """4x4 ``T_N<-I``: the common LiDAR frame into the INS navigation frame."""
    rows, translation = _NAV_FROM_COMMON
    return make_pose(_nearest_rotation(rows), np.asarray(translation))


def sensor_to_sensor(source: str, target: str) -> np.ndarray:
    """4x4 transform taking points of ``source`` into the frame of ``target``:
    ``inv(T_I<-target) @ T_I<-source`` (e.g. ``sensor_to_sensor("Avia", "Aeva")``)."""
    return invert_pose(common_from_sensor(target)) @ common_from_sensor(source)


def sensor_pose_from_ins(ins_poses: np.ndarray, sensor: str) -> np.ndarray:
    """(..., 4, 4) INS poses (world <- N) -> sensor poses T_w<-N @ T_N<-I @ T_I<-S (world <- S)."""
    return np.asarray(ins_poses, dtype=np.float64) @ (
        nav_from_common() @ common_from_sensor(sensor)
    )
