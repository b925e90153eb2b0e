"""Sensor models: ray patterns, range and return models, and mountings of the simulated LiDARs."""

from __future__ import annotations

from helios_lpr.sensors.aeva import AEVA
from helios_lpr.sensors.livox import AVIA
from helios_lpr.sensors.mounting import mounting_pose
from helios_lpr.sensors.ouster import OS1_64, OS2_128
from helios_lpr.sensors.specs import RayPattern, SensorSpec
from helios_lpr.sensors.velodyne import HDL64, VLP16

SENSOR_SPECS: dict[str, SensorSpec] = {
    s.name: s for s in (AEVA, AVIA, OS2_128, VLP16, OS1_64, HDL64)
}


def get_sensor(name: str) -> SensorSpec:
    """The spec of a sensor by folder token (`Aeva`, `Avia`, `Ouster`, `Velodyne`, `OS1`,
    `HDL64`)."""
    try:
        return SENSOR_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; known: {', '.join(SENSOR_SPECS)}") from None


__all__ = ["SENSOR_SPECS", "RayPattern", "SensorSpec", "get_sensor", "mounting_pose"]
