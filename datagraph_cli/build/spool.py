"""Point clouds a build needs again later, kept on disk instead of in memory.

``PointRecords`` is the file: point clouds appended as float32 records, read back by key. Two parts of
the build keep clouds this way, so that memory does not grow with the mission:

- the keyframe spool (``KeyframeSpool``): with loop closure the places are cut from the optimised
  trajectory, which exists only once the whole log is registered. Rather than holding the scans or
  decoding and deskewing the log a second time, the build writes each scan that can become a keyframe
  and replays it after the optimisation (``read`` gives one scan back before that: the repair of
  degraded spans looks at a few);
- the loop closer's closed local maps (``build.loop_closure``), read back when a later map's closure
  candidate against one of them is verified.

The keyframe spool writes only what the segmenter can use: a scan once the robot moved ``distance`` or
turned ``angle`` since the last one kept (half the keyframe spacing, so every keyframe of the corrected
trajectory has a kept scan within half a spacing), its points within ``reach`` (horizontal, sensor
frame) of the sensor, thinned to ``voxel`` when dense. A file lives in the store's temporary folder and
is deleted by ``close`` (``with ...:`` deletes it on the way out, whether the build finished or failed),
and with that folder before the store is committed.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from datagraph_cli.build.kiss import voxel_downsample
from datagraph_cli.build.places import Segmenter


class PointRecords:
    """Point clouds in one file at ``path``, one float32 record per key, read back as float64."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file = open(path, "wb")  # closed by close()
        self._index: dict[int, tuple[int, int]] = {}  # key -> (offset, points)
        self.bytes = 0

    def write(self, key: int, points: np.ndarray) -> None:
        """Keep ``points`` (N,3) under ``key`` (float32 on disk)."""
        data = np.ascontiguousarray(points, dtype=np.float32).tobytes()
        self._index[key] = (self.bytes, len(points))
        self._file.write(data)
        self.bytes += len(data)

    def read(self, key: int) -> np.ndarray | None:
        """The points kept under ``key`` (float64), or None when none were."""
        kept = self._index.get(key)
        if kept is None:
            return None
        self._file.flush()
        with open(self.path, "rb") as f:
            return _points_at(f, *kept)

    def close(self) -> None:
        """Close and delete the file (idempotent)."""
        self._file.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> PointRecords:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class KeyframeSpool(PointRecords):
    """The scans that can become keyframes, by scan index (registered order), in the sensor frame."""

    def __init__(self, path: Path, distance: float, angle_deg: float, reach: float, voxel: float, thin_at: int) -> None:
        super().__init__(path)
        self.distance, self.angle, self.reach, self.voxel, self.thin_at = distance, angle_deg, reach, voxel, thin_at
        self._last: np.ndarray | None = None

    def add(self, index: int, pose: np.ndarray, points: np.ndarray) -> None:
        """Scan ``index`` (registered order) at its odometry pose; kept when it can be a keyframe."""
        # The segmenter's own keyframe rule, at half its spacing (the module's docstring says why).
        if not Segmenter._moved(self._last, pose, self.distance, self.angle):
            return
        self._last = pose
        near = np.compress(points[:, 0] ** 2 + points[:, 1] ** 2 <= self.reach * self.reach, points, axis=0)
        if len(near) > self.thin_at:
            near = voxel_downsample(near, self.voxel)
        self.write(index, near)

    def replay(self, count: int) -> Iterator[np.ndarray | None]:
        """For every scan index below ``count``: its kept points (float64, sensor frame) or None.

        Read record by record in file order (not memory-mapped: mapped pages would count as the
        build's own memory and grow with the log)."""
        self._file.close()
        try:
            with open(self.path, "rb") as f:
                for index in range(count):
                    kept = self._index.get(index)
                    if kept is None:
                        yield None
                        continue
                    yield _points_at(f, *kept)
        finally:
            self.close()

    def __enter__(self) -> KeyframeSpool:
        return self


def _points_at(f: BinaryIO, offset: int, n: int) -> np.ndarray:
    """The ``n`` points (float64) of the record at ``offset`` of the open spool file ``f``."""
    f.seek(offset)
    return np.fromfile(f, dtype=np.float32, count=3 * n).astype(np.float64).reshape(n, 3)
