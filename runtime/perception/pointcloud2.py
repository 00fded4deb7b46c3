"""ROS 2 sensor_msgs/PointCloud2 in CDR, as zenoh-bridge-ros2dds carries it, decoded with numpy.

zenoh-bridge-ros2dds routes a ROS 2 topic `/ns/points` to the zenoh key `ns/points` (its default
mapping; a namespace option may prefix it) and passes the DDS serialized payload through as-is:
a 4-byte encapsulation header (0x00 0x01 little-endian CDR, 0x00 0x00 big-endian), then the
message in classic CDR, every primitive aligned to its size counted from the end of that header:

    header.stamp.sec int32, header.stamp.nanosec uint32, header.frame_id string
    height uint32, width uint32
    fields sequence<PointField{name string, offset uint32, datatype uint8, count uint32}>
    is_bigendian bool, point_step uint32, row_step uint32, data sequence<uint8>, is_dense bool

(a CDR string is a uint32 length counting its NUL, the bytes, the NUL). The point data is then read
with a numpy structured dtype built from `fields` (offsets, types, byte order from is_bigendian;
row padding via row_step; unknown fields skipped), so any driver's layout (x y z intensity ring
time, padded to 32 bytes, float64 coordinates...) decodes without ROS. is_dense false means rows
may hold NaN: they are kept for the detector, which drops and counts them.
"""

from __future__ import annotations

import struct

import numpy as np

from runtime.perception.cloud import MAX_CLOUD_BYTES, MAX_CLOUD_POINTS, CloudRejected, PointCloud

# sensor_msgs/PointField datatypes -> numpy kinds (size follows from the kind).
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
NUMPY_TO_DATATYPE = {v: k for k, v in DATATYPES.items()}
_MAX_FIELDS = 64
_MAX_POINT_STEP = 4096  # bytes a point: real layouts are 16-64 (numpy's dtype refuses 2^31 and up)
_MAX_STRING = 1024
# The largest serialized message taken: a PointCloud2 row may carry more than x y z intensity
# (ring, time, padding), so twice the bus layout's limit for the same number of points.
MAX_POINTCLOUD2_BYTES = 2 * MAX_CLOUD_BYTES


def _bad(detail: str) -> CloudRejected:
    return CloudRejected("pointcloud2", "cdr", detail)


class _Reader:
    """Classic CDR reader: alignment counted from the end of the encapsulation header."""

    def __init__(self, data: bytes, little: bool) -> None:
        self.data = data
        self.pos = 4
        self.end = "<" if little else ">"

    def _take(self, fmt: str, size: int):
        self.pos += (-(self.pos - 4)) % size
        if self.pos + size > len(self.data):
            raise _bad(f"truncated at byte {self.pos}")
        (value,) = struct.unpack_from(self.end + fmt, self.data, self.pos)
        self.pos += size
        return value

    def u8(self) -> int:
        return self._take("B", 1)

    def i32(self) -> int:
        return self._take("i", 4)

    def u32(self) -> int:
        return self._take("I", 4)

    def string(self) -> str:
        n = self.u32()
        if n == 0 or n > _MAX_STRING or self.pos + n > len(self.data):
            raise _bad(f"string of length {n} at byte {self.pos}")
        raw = self.data[self.pos : self.pos + n]
        self.pos += n
        if raw[-1] != 0:
            raise _bad("string without its NUL")
        return raw[:-1].decode("utf-8", errors="replace")

    def octets(self) -> memoryview:
        n = self.u32()
        if self.pos + n > len(self.data):
            raise _bad(f"data of {n} bytes at byte {self.pos} exceeds the message")
        view = memoryview(self.data)[self.pos : self.pos + n]
        self.pos += n
        return view


def decode_pointcloud2(data: bytes | bytearray | memoryview) -> PointCloud:
    """A serialized PointCloud2 -> PointCloud (x, y, z float32 and intensity if present)."""
    if len(data) > MAX_POINTCLOUD2_BYTES:  # before the copy below: never copy a hostile blob
        raise CloudRejected("pointcloud2", "too_large", f"{len(data)} bytes > {MAX_POINTCLOUD2_BYTES}")
    data = bytes(data)
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise _bad(f"not a CDR encapsulation header: {data[:4].hex()}")
    r = _Reader(data, little=data[1] == 1)
    sec, nanosec = r.i32(), r.u32()
    frame_id = r.string()
    height, width = r.u32(), r.u32()
    n_fields = r.u32()
    if n_fields > _MAX_FIELDS:
        raise _bad(f"{n_fields} fields")
    fields: dict[str, tuple[int, int, int]] = {}
    for _ in range(n_fields):
        name = r.string()
        offset, datatype, count = r.u32(), r.u8(), r.u32()
        fields[name] = (offset, datatype, count)
    big = bool(r.u8())
    point_step, row_step = r.u32(), r.u32()
    payload = r.octets()
    r.u8()  # is_dense: rows may be NaN either way; the detector checks every row
    if sec < 0 or nanosec >= 1_000_000_000:
        raise CloudRejected("pointcloud2", "stamp", f"stamp {sec} s {nanosec} ns")
    n = height * width
    if n > MAX_CLOUD_POINTS:
        raise CloudRejected("pointcloud2", "too_large", f"{n} points > {MAX_CLOUD_POINTS}")
    if row_step < width * point_step or len(payload) != height * row_step:
        raise CloudRejected(
            "pointcloud2",
            "size",
            f"{len(payload)} data bytes for {height} x {width} points, point_step {point_step}, "
            f"row_step {row_step}",
        )
    if point_step > _MAX_POINT_STEP:
        raise CloudRejected("pointcloud2", "layout", f"point_step {point_step} > {_MAX_POINT_STEP} bytes")
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise CloudRejected("pointcloud2", "layout", f"no field {', '.join(missing)}")
    order = ">" if big else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "intensity"):
        if name not in fields:
            continue
        offset, datatype, count = fields[name]
        if datatype not in DATATYPES or count != 1:
            raise CloudRejected("pointcloud2", "layout", f"field {name}: datatype {datatype}, count {count}")
        kind = DATATYPES[datatype]
        if offset + int(kind[1]) > point_step:
            raise CloudRejected("pointcloud2", "layout", f"field {name} ends past point_step {point_step}")
        names.append(name)
        formats.append(order + kind)
        offsets.append(offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    raw = np.frombuffer(payload, dtype=np.uint8)
    if n == 0:
        rows = np.zeros(0, dtype=dtype)
    else:
        # Padding at the end of each row (row_step > width * point_step) is cut off before viewing.
        body = raw.reshape(height, row_step)[:, : width * point_step]
        rows = np.ascontiguousarray(body).view(dtype).reshape(n)
    pts = np.empty((n, 3), dtype=np.float32)
    for i, c in enumerate("xyz"):
        pts[:, i] = rows[c]
    intensity = rows["intensity"].astype(np.float32) if "intensity" in names else None
    return PointCloud(sec + nanosec * 1e-9, pts, intensity, 0, frame_id)


class _Writer:
    def __init__(self, little: bool) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00" if little else b"\x00\x00\x00\x00")
        self.end = "<" if little else ">"

    def _put(self, fmt: str, size: int, value) -> None:
        self.buf += b"\x00" * ((-(len(self.buf) - 4)) % size)
        self.buf += struct.pack(self.end + fmt, value)

    def string(self, s: str) -> None:
        raw = s.encode() + b"\x00"
        self._put("I", 4, len(raw))
        self.buf += raw


def encode_pointcloud2(
    stamp: float,
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    *,
    frame_id: str = "lidar",
    little_endian: bool = True,
    data_big_endian: bool = False,
    xyz_type: str = "f4",
    point_step: int | None = None,
    row_padding: int = 0,
    height: int = 1,
    is_dense: bool = True,
) -> bytes:
    """A PointCloud2 message as a ROS 2 driver would publish it (tests and the simulator's ROS mode)."""
    pts = np.asarray(points, dtype=float)
    n = pts.shape[0]
    if n % height:
        raise ValueError(f"{n} points do not fill {height} rows")
    width = n // height
    size = np.dtype(xyz_type).itemsize
    layout = [("x", 0, xyz_type), ("y", size, xyz_type), ("z", 2 * size, xyz_type)]
    if intensity is not None:
        layout.append(("intensity", 3 * size, "f4"))
    natural = layout[-1][1] + np.dtype(layout[-1][2]).itemsize
    step = point_step or natural
    if step < natural:
        raise ValueError(f"point_step {step} < {natural}")
    order = ">" if data_big_endian else "<"
    dtype = np.dtype(
        {
            "names": [f[0] for f in layout],
            "formats": [order + f[2] for f in layout],
            "offsets": [f[1] for f in layout],
            "itemsize": step,
        }
    )
    rows = np.zeros(n, dtype=dtype)
    for i, c in enumerate("xyz"):
        rows[c] = pts[:, i]
    if intensity is not None:
        rows["intensity"] = intensity
    row_step = width * step + row_padding
    body = np.zeros((height, row_step), dtype=np.uint8)
    if n:
        body[:, : width * step] = rows.view(np.uint8).reshape(height, width * step)
    w = _Writer(little_endian)
    sec, nanosec = divmod(round(stamp * 1e9), 1_000_000_000)
    w._put("i", 4, sec)
    w._put("I", 4, nanosec)
    w.string(frame_id)
    w._put("I", 4, height)
    w._put("I", 4, width)
    w._put("I", 4, len(layout))
    for name, offset, kind in layout:
        w.string(name)
        w._put("I", 4, offset)
        w._put("B", 1, NUMPY_TO_DATATYPE[kind])
        w._put("I", 4, 1)
    w._put("B", 1, int(data_big_endian))
    w._put("I", 4, step)
    w._put("I", 4, row_step)
    w._put("I", 4, body.size)
    w.buf += body.tobytes()
    w._put("B", 1, int(is_dense))
    return bytes(w.buf)
