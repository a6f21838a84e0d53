"""The keyframe spool: the scans places may need, kept on disk until the trajectory is final.

With loop closure the places are cut from the optimised trajectory, which exists only once the whole
log is registered. Rather than holding the scans (memory would grow with the mission) or decoding and
deskewing the log a second time, the build writes each scan that can become a keyframe to one file in
the store's temporary folder and replays it after the optimisation (``read`` gives one scan back
before that: the repair of degraded spans looks at a few).

Only what the segmenter can use is written: a scan once the robot moved ``distance`` or turned
``angle`` since the last one kept (half the keyframe spacing, so every keyframe of the corrected
trajectory has a kept scan within half a spacing), its points within ``reach`` (horizontal, sensor
frame) of the sensor, thinned to ``voxel`` when dense, as float32. The file is deleted with the
temporary folder, before the store is committed; ``with KeyframeSpool(...) as spool:`` deletes it on the
way out, whether the build finished or failed.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from datagraph_cli.build.kiss import voxel_downsample
from datagraph_cli.build.places import Segmenter


class KeyframeSpool:
    def __init__(self, path: Path, distance: float, angle_deg: float, reach: float, voxel: float, thin_at: int) -> None:
        self.path = path
        self._file = open(path, "wb")  # closed by close(): at the end of replay() or of the with block
        self.distance, self.angle, self.reach, self.voxel, self.thin_at = distance, angle_deg, reach, voxel, thin_at
        self._index: dict[int, tuple[int, int]] = {}  # scan index -> (offset, points)
        self._last: np.ndarray | None = None
        self.bytes = 0

    def add(self, index: int, pose: np.ndarray, points: np.ndarray) -> None:
        """Scan ``index`` (registered order) at its odometry pose; kept when it can be a keyframe."""
        # The segmenter's own keyframe rule, at half its spacing (the module's docstring says why).
        if not Segmenter._moved(self._last, pose, self.distance, self.angle):
            return
        self._last = pose
        near = np.compress(points[:, 0] ** 2 + points[:, 1] ** 2 <= self.reach * self.reach, points, axis=0)
        if len(near) > self.thin_at:
            near = voxel_downsample(near, self.voxel)
        data = np.ascontiguousarray(near, dtype=np.float32).tobytes()
        self._index[index] = (self.bytes, len(near))
        self._file.write(data)
        self.bytes += len(data)

    def read(self, index: int) -> np.ndarray | None:
        """Scan ``index``'s kept points (float64, sensor frame), or None when it was not kept: for a
        look at a few scans before the replay (the repair of degraded spans, ``build.repair``)."""
        kept = self._index.get(index)
        if kept is None:
            return None
        self._file.flush()
        with open(self.path, "rb") as f:
            return _points_at(f, *kept)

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

    def close(self) -> None:
        """Close and delete the file (idempotent)."""
        self._file.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> KeyframeSpool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _points_at(f: BinaryIO, offset: int, n: int) -> np.ndarray:
    """The ``n`` points (float64) of the record at ``offset`` of the open spool file ``f``."""
    f.seek(offset)
    return np.fromfile(f, dtype=np.float32, count=3 * n).astype(np.float64).reshape(n, 3)
