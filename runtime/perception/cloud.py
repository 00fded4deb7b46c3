"""The point-cloud frame on the bus (`ugv/<id>/sensor/points`): a small header, then float32 rows.

Layout (all little-endian; docs/perception.md, "Bus layout"):

    offset size  field
    0      4     magic b"UGVP"
    4      1     version (1)
    5      1     columns: 3 (x, y, z) or 4 (x, y, z, intensity)
    6      2     reserved, 0
    8      8     stamp: float64, the sensor's frame time (s, the sensor's clock)
    16     8     seq: uint64, the publisher's frame counter
    24     4     n: uint32, number of points
    28     4     reserved, 0
    32     4 n c float32 rows, row-major, in the sensor frame Sigma_L (m)

32 + 16 n bytes for 4 columns (640 KB for 40 000 points): binary because JSON would be ~5x larger
and ~100x slower to parse. Non-finite coordinates are legal (a sensor's "no return", as in a
ROS cloud with is_dense false): the detector drops those rows and counts them. Anything else
malformed is a `CloudRejected` with a short reason, so the node counts it and drops the frame.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

from runtime.messages import MAX_STAMP_S, PayloadRejected

MAGIC = b"UGVP"
VERSION = 1
HEADER = struct.Struct("<4sBBHdQII")  # 32 bytes
MAX_CLOUD_POINTS = 500_000  # ~3x an 80-line lidar's full frame; a larger claim is garbage
MAX_CLOUD_BYTES = HEADER.size + 16 * MAX_CLOUD_POINTS
KEY = "sensor/points"

# Reasons of a rejected cloud (beside runtime.messages.REASONS), for per-reason drop counts.
CLOUD_REASONS = ("truncated", "magic", "version", "layout", "size", "stamp", "too_large", "cdr")


class CloudRejected(PayloadRejected):
    """A cloud that cannot be trusted at all (not even its stamp): count it, drop it."""


@dataclass(frozen=True)
class PointCloud:
    """One lidar frame: the sensor's stamp and its points (N, 3) float32, optional intensity (N,)."""

    stamp: float
    points: np.ndarray
    intensity: np.ndarray | None = None
    seq: int = 0
    frame_id: str = ""

    def __len__(self) -> int:
        return int(self.points.shape[0])


def as_points(array: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """An (N, 3) or (N, 4) array -> float32 points (N, 3) and intensity (N,) or None."""
    a = np.asarray(array)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise ValueError(f"a cloud is an N x 3 or N x 4 array, got shape {a.shape}")
    a = a.astype(np.float32, copy=False)
    return a[:, :3], (a[:, 3] if a.shape[1] == 4 else None)


def encode_cloud(
    stamp: float, points: np.ndarray, intensity: np.ndarray | None = None, seq: int = 0
) -> bytes:
    """The bus bytes of one frame (the world node and tests produce clouds with this)."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be N x 3, got {pts.shape}")
    if not (math.isfinite(stamp) and 0.0 <= stamp <= MAX_STAMP_S):
        raise ValueError(f"stamp {stamp!r} out of range")
    if pts.shape[0] > MAX_CLOUD_POINTS:
        raise ValueError(f"{pts.shape[0]} points > {MAX_CLOUD_POINTS}")
    rows = np.column_stack([pts, np.asarray(intensity, dtype=np.float32)]) if intensity is not None else pts
    head = HEADER.pack(MAGIC, VERSION, rows.shape[1], 0, float(stamp), int(seq), rows.shape[0], 0)
    return head + rows.astype("<f4", copy=False).tobytes()


def decode_cloud(data: bytes | bytearray | memoryview) -> PointCloud:
    """Validate one frame of the bus layout; CloudRejected (with a reason) if it is malformed."""
    size = len(data)
    if size > MAX_CLOUD_BYTES:
        raise CloudRejected(KEY, "too_large", f"{size} bytes > {MAX_CLOUD_BYTES}")
    if size < HEADER.size:
        raise CloudRejected(KEY, "truncated", f"{size} bytes < the {HEADER.size}-byte header")
    magic, version, cols, _, stamp, seq, n, _ = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise CloudRejected(KEY, "magic", f"magic {magic!r} != {MAGIC!r}")
    if version != VERSION:
        raise CloudRejected(KEY, "version", f"version {version} != {VERSION}")
    if cols not in (3, 4):
        raise CloudRejected(KEY, "layout", f"{cols} columns (3 or 4 expected)")
    if n > MAX_CLOUD_POINTS:
        raise CloudRejected(KEY, "too_large", f"{n} points > {MAX_CLOUD_POINTS}")
    if size != HEADER.size + 4 * cols * n:
        raise CloudRejected(KEY, "size", f"{size} bytes for {n} x {cols} float32 (+{HEADER.size})")
    if not (math.isfinite(stamp) and 0.0 <= stamp <= MAX_STAMP_S):
        raise CloudRejected(KEY, "stamp", f"stamp {stamp!r} out of range")
    rows = np.frombuffer(data, dtype="<f4", count=n * cols, offset=HEADER.size).reshape(n, cols)
    rows = rows.astype(np.float32)  # native order, and a copy the caller owns (the buffer may be reused)
    return PointCloud(float(stamp), rows[:, :3], rows[:, 3] if cols == 4 else None, int(seq))
