"""`sensor_msgs/PointCloud2` and Livox `CustomMsg` -> points and per-point firing times, with NumPy.

A PointCloud2 carries a field table (name, byte offset, datatype, count) and `point_step` bytes
per point; `cloud_records` turns it into a NumPy structured dtype with those offsets and views the
data buffer through it (rows padded to `row_step` are handled; one copy per message, no Python loop
over points). Livox `CustomMsg` is not a PointCloud2: its point array is decoded from the
serialized bytes (`livox_custom_records`, ROS 1 packed 19-byte points or CDR 20-byte strides).

Which field is the firing time and which the intensity depends on the driver (`DRIVERS`, matched
on field names, most specific first):

| driver | identifying fields | time field, unit | intensity |
|---|---|---|---|
| aeva (HeLiPR File Player) | velocity, time_offset_ns | time_offset_ns, ns after | reflectivity |
| ouster (ouster-ros original) | t, ambient | t (u32), ns after stamp | intensity |
| ouster-native (ouster-ros native) | t, signal | t (u32), ns after stamp | signal |
| livox2 (livox_ros_driver2 cloud) | tag, line, timestamp | timestamp f64, absolute ns | intensity |
| velodyne (velodyne_pointcloud XYZIRT) | ring, time | time (f32), s after stamp | intensity |
| nebula (Autoware nebula) | time_stamp | time_stamp (u32), ns after stamp | intensity |
| hesai-robosense (XYZIRT) | ring, timestamp | timestamp (f64), absolute s | intensity |
| livox (livox_ros_driver CustomMsg) | (message type) | timebase + offset_time ns | reflectivity |
| generic | x, y, z | none (not undistorted) | intensity, signal, reflectivity |

Times are returned in seconds after the message stamp; intensities as the scan readers scale raw
values (`io.scans`: /256, clipped to [0, 1]). Rows with a NaN/inf coordinate, intensity or time are
dropped together with their times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from helios_lpr.io.errors import ScanFormatError

RAW_FULL_SCALE = 256.0
# sensor_msgs/PointField datatypes -> NumPy type codes (without byte order)
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
LIVOX_CUSTOM_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
LIVOX_POINT_DTYPE = np.dtype(
    [
        ("offset_time", "<u4"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("reflectivity", "u1"),
        ("tag", "u1"),
        ("line", "u1"),
    ]
)  # 19 bytes, packed as ROS 1 serializes it


@dataclass(frozen=True)
class Driver:
    """One driver's point layout: what identifies it, its time field and unit, its intensity.

    time_scale_s: seconds per unit of the time field; time_absolute: the field holds absolute
    times (minus the message stamp gives the offset); sensor: our sensor token (None: unknown).
    """

    name: str
    signature: frozenset[str]
    time_field: str | None
    time_scale_s: float
    time_absolute: bool
    intensity_field: str | None
    sensor: str | None


def _driver(name, signature, time, scale, absolute, intensity, sensor) -> Driver:
    return Driver(name, frozenset(signature), time, scale, absolute, intensity, sensor)


DRIVERS: tuple[Driver, ...] = (
    _driver("aeva", ("velocity", "time_offset_ns"), "time_offset_ns", 1e-9, False, "reflectivity",
            "Aeva"),
    _driver("ouster", ("t", "ambient"), "t", 1e-9, False, "intensity", "Ouster"),
    _driver("ouster-native", ("t", "signal"), "t", 1e-9, False, "signal", "Ouster"),
    _driver("livox2", ("tag", "line", "timestamp"), "timestamp", 1e-9, True, "intensity", "Avia"),
    _driver("velodyne", ("ring", "time"), "time", 1.0, False, "intensity", "Velodyne"),
    _driver("nebula", ("time_stamp",), "time_stamp", 1e-9, False, "intensity", None),
    _driver("hesai-robosense", ("ring", "timestamp"), "timestamp", 1.0, True, "intensity", None),
)  # fmt: skip
LIVOX_CUSTOM = _driver("livox", (), "offset_time", 1e-9, True, "reflectivity", "Avia")
INTENSITY_ALIASES = ("intensity", "signal", "reflectivity")


def generic_driver(names: set[str] | frozenset[str]) -> Driver:
    """No known time field: xyz and the first intensity alias present (none: intensity 0)."""
    intensity = next((name for name in INTENSITY_ALIASES if name in names), None)
    return _driver("generic", (), None, 1.0, False, intensity, None)


def detect_driver(names: set[str] | frozenset[str]) -> Driver:
    """The first driver of `DRIVERS` whose identifying fields are all in `names`, else generic."""
    for driver in DRIVERS:
        if driver.signature <= names:
            return driver
    return generic_driver(names)


def cloud_dtype(fields: list, point_step: int, bigendian: bool, where: str) -> np.dtype:
    """A structured dtype of `point_step` bytes from a PointField table (name, offset, datatype,
    count). Raises ScanFormatError (naming `where`) for an unknown datatype, a field past the end
    of the point, duplicate names, or no x, y, z."""
    order = ">" if bigendian else "<"
    names, formats, offsets = [], [], []
    for field in fields:
        code = POINT_FIELD_TYPES.get(int(field.datatype))
        if code is None:
            raise ScanFormatError(
                f"{where}: field {field.name!r} has unknown PointField datatype {field.datatype} "
                f"(known: 1..8)"
            )
        count = max(int(field.count), 1)
        fmt = np.dtype(order + code) if count == 1 else np.dtype((order + code, (count,)))
        if int(field.offset) + fmt.itemsize > point_step:
            raise ScanFormatError(
                f"{where}: field {field.name!r} (offset {field.offset}, {fmt.itemsize} bytes) runs "
                f"past point_step {point_step}"
            )
        if field.name in names:
            raise ScanFormatError(f"{where}: field {field.name!r} appears twice")
        names.append(field.name)
        formats.append(fmt)
        offsets.append(int(field.offset))
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ScanFormatError(
            f"{where}: point fields {names} lack {missing}: not a point cloud this reader knows"
        )
    spec = {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    return np.dtype(spec)


def cloud_records(message, where: str) -> np.ndarray:
    """(height * width,) structured records of a deserialized PointCloud2 (its own dtype)."""
    step, width, height = int(message.point_step), int(message.width), int(message.height)
    dtype = cloud_dtype(list(message.fields), step, bool(message.is_bigendian), where)
    data = np.asarray(message.data, dtype=np.uint8)
    row_step = int(message.row_step) or width * step
    if row_step < width * step or len(data) < row_step * height:
        raise ScanFormatError(
            f"{where}: {len(data)} data bytes do not hold {height} rows of {width} points x "
            f"{step} bytes (row_step {row_step}): truncated message"
        )
    rows = data[: row_step * height].reshape(height, row_step)[:, : width * step]  # (H, W * step)
    return np.ascontiguousarray(rows).reshape(-1).view(dtype)  # (H * W,)


def livox_custom_records(raw: bytes | memoryview, cdr: bool, where: str) -> tuple[int, np.ndarray]:
    """Serialized `livox_ros_driver(2)/CustomMsg` -> (timebase_ns, (N,) LIVOX_POINT_DTYPE records).

    ROS 1 packs the 19-byte points; CDR aligns each point's u32 to 4 bytes (20-byte stride, the
    last point unpadded). The header is skipped by reading its string length; `point_num` must
    agree with the array length.
    """
    buf = memoryview(raw).cast("B")
    pos = _Cursor(buf, base=4 if cdr else 0, where=where)
    if not cdr:
        pos.skip(4)  # seq
    pos.skip(8)  # stamp sec, nsec
    pos.skip(pos.u4())  # frame_id (CDR: the length counts the closing NUL)
    timebase = pos.u8()
    point_num = pos.u4()
    pos.skip(4)  # lidar_id u8, rsvd u8[3]
    count = pos.u4()
    if count != point_num:
        raise ScanFormatError(f"{where}: CustomMsg point_num {point_num} but {count} points")
    stride = 20 if cdr else 19
    need = count * stride - (stride - 19) if count else 0
    start = pos.offset
    if start + need > len(buf):
        raise ScanFormatError(
            f"{where}: CustomMsg of {count} points needs {need} bytes, {len(buf) - start} left: "
            "truncated message"
        )
    raw_points = np.frombuffer(buf, np.uint8, count=need, offset=start)
    if cdr and count:  # pad to whole strides, then drop the pad byte of each point
        raw_points = np.concatenate([raw_points, np.zeros(1, np.uint8)]).reshape(count, 20)[:, :19]
    return timebase, np.ascontiguousarray(raw_points).reshape(-1).view(LIVOX_POINT_DTYPE)


class _Cursor:
    """Little-endian reads from a serialized message; CDR aligns to the size read (from `base`)."""

    def __init__(self, buf: memoryview, base: int, where: str) -> None:
        self.buf, self.base, self.offset, self.where = buf, base, base, where
        self.cdr = base > 0

    def _take(self, size: int) -> int:
        if self.cdr:
            self.offset += -(self.offset - self.base) % size
        if self.offset + size > len(self.buf):
            raise ScanFormatError(f"{self.where}: message ends inside its header (truncated)")
        at = self.offset
        self.offset += size
        return at

    def skip(self, size: int) -> None:
        if self.offset + size > len(self.buf):
            raise ScanFormatError(f"{self.where}: message ends inside its header (truncated)")
        self.offset += size

    def u4(self) -> int:
        return int.from_bytes(self.buf[(at := self._take(4)) : at + 4], "little")

    def u8(self) -> int:
        return int.from_bytes(self.buf[(at := self._take(8)) : at + 8], "little")


def timed_points(
    records: np.ndarray, driver: Driver, stamp_ns: int, time_base_ns: int | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Records of `driver` -> (N, 4) float32 x, y, z, intensity in [0, 1] and (N,) float64 firing
    times in s after `stamp_ns` (None when the driver has no time field). Non-finite rows dropped.

    time_base_ns: for the Livox CustomMsg, its `timebase` (offset_time counts from it).
    """
    points = np.empty((len(records), 4), np.float32)  # (N, 4)
    for column, axis in enumerate("xyz"):
        points[:, column] = records[axis]
    points[:, 3] = _intensity(records, driver.intensity_field)
    times = _times_s(records, driver, stamp_ns, time_base_ns)
    from helios_lpr.io.scans import finite_rows

    keep = finite_rows(points)  # column by column: faster than a reduction over a 4-wide axis
    if times is not None:
        keep &= np.isfinite(times)
        times = times[keep]
    return points[keep], times


def _intensity(records: np.ndarray, field: str | None) -> np.ndarray:
    if field is None:
        return np.zeros(len(records), np.float32)
    values = records[field].astype(np.float32)
    if values.ndim > 1:
        values = values[:, 0]
    with np.errstate(invalid="ignore"):
        values = values / np.float32(RAW_FULL_SCALE)
    values[~np.isfinite(values)] = np.nan  # dropped with the row, not clipped to 0 or 1
    return np.clip(values, 0.0, 1.0)


def _times_s(
    records: np.ndarray, driver: Driver, stamp_ns: int, time_base_ns: int | None
) -> np.ndarray | None:
    if driver.time_field is None:
        return None
    values = records[driver.time_field]
    if time_base_ns is not None:  # integer ns from the base: exact before the float conversion
        return (values.astype(np.int64) + (int(time_base_ns) - int(stamp_ns))) * driver.time_scale_s
    if not driver.time_absolute:
        return values.astype(np.float64) * driver.time_scale_s
    # absolute: subtract the stamp in the field's own unit first (f64 keeps ~0.3 us at 1.7e18 ns)
    stamp_in_unit = int(stamp_ns) * 1e-9 / driver.time_scale_s
    return (values.astype(np.float64) - stamp_in_unit) * driver.time_scale_s
