"""Trajectory files and metrics: TUM / KITTI I/O, quaternions, Umeyama alignment, ATE.

Conventions (the same as evo):
- TUM: one line per pose, ``t x y z qx qy qz qw``; ``t`` in seconds with nanosecond precision,
  quaternion scalar-last. Stamps are kept as integer nanoseconds end to end so no float rounding
  creeps in (``1700000000.123456789`` does not survive a float64 round trip).
- KITTI: 12 values per line, the top 3x4 of the pose, row-major.
- ``ate_rmse`` is ``evo_ape -a``: translation RMSE after a rigid (SE(3)) least-squares alignment.
"""

from __future__ import annotations

from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from datagraph_cli.errors import InputError
from datagraph_cli.formats.graph import MAX_COORD_M

_NS_PER_S = 1_000_000_000
_MIN_QUATERNION_NORM = 1e-6  # a quaternion shorter than this has no direction to normalise to


def _format_stamp(ns: int) -> str:
    """Seconds with exactly 9 decimals, formatted from integer nanoseconds (no float on the way)."""
    sign = "-" if ns < 0 else ""
    sec, frac = divmod(abs(int(ns)), _NS_PER_S)
    return f"{sign}{sec}.{frac:09d}"


_MAX_STAMP_S = Decimal(2**63 - 1) / _NS_PER_S  # integer nanoseconds in an int64: about 292 years either way


def _parse_stamp(text: str) -> int:
    """Seconds (any number of decimals, or exponent form) to integer nanoseconds, exactly; ValueError
    saying why for a stamp that is not finite seconds or does not fit in int64 nanoseconds."""
    sec, _, frac = text.partition(".")
    if (sec + frac).isascii() and sec.isdigit() and frac.isdigit() and len(frac) <= 9:
        ns = int(sec) * _NS_PER_S + int(frac.ljust(9, "0"))  # the form write_tum writes, in integers alone
        if ns <= 2**63 - 1:
            return ns
    try:
        seconds = Decimal(text)
    except InvalidOperation:
        seconds = Decimal("NaN")
    if not seconds.is_finite():
        raise ValueError(f"bad TUM timestamp {text!r}: expected seconds such as 1700000000.123456789")
    if abs(seconds) > _MAX_STAMP_S:
        raise ValueError(f"timestamp {text!r} is out of range: expected seconds such as 1700000000.123456789")
    return int((seconds * _NS_PER_S).to_integral_value())


def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation matrix to a unit quaternion ``(qx, qy, qz, qw)`` with ``qw >= 0`` (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    if q[3] < 0.0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def quaternion_to_rotation(q) -> np.ndarray:
    """Quaternion ``(qx, qy, qz, qw)`` (normalised here) to a 3x3 rotation matrix."""
    q = np.asarray(q, dtype=np.float64)
    return _quaternions_to_rotations((q / np.linalg.norm(q))[None])[0]


def rotation_angle_deg(T: np.ndarray) -> float:
    """The angle (degrees) of a rotation or pose's rotation."""
    c = (float(np.trace(np.asarray(T)[:3, :3])) - 1.0) / 2.0
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, c)))))


def _as_poses(poses) -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise InputError(f"poses must have shape (M, 4, 4), got {arr.shape}")
    return arr


def write_tum(path, stamps_ns, poses) -> None:
    """Write a TUM trajectory: ``t x y z qx qy qz qw`` per pose, ``t`` from integer nanoseconds."""
    poses = _as_poses(poses)
    stamps = [int(s) for s in stamps_ns]
    if len(stamps) != len(poses):
        raise InputError(f"{len(stamps)} stamps for {len(poses)} poses: pass one stamp per pose")
    lines = []
    for ns, T in zip(stamps, poses):
        values = [*T[:3, 3], *rotation_to_quaternion(T[:3, :3])]
        text = " ".join(f"{v:.9f}" for v in values).replace("-0.000000000", "0.000000000")
        lines.append(f"{_format_stamp(ns)} {text}\n")
    Path(path).write_text("".join(lines))


def read_tum(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: ``(stamps_ns int64 (M,), poses (M, 4, 4))``. ``#`` comments and blank lines skipped."""
    stamps, values = read_tum_values(path)
    poses = np.broadcast_to(np.eye(4), (len(values), 4, 4)).copy()
    poses[:, :3, :3] = _quaternions_to_rotations(values[:, 3:])
    poses[:, :3, 3] = values[:, :3]
    return stamps, poses


def read_tum_values(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory as written: ``(stamps_ns int64 (M,), values (M, 7))``, a row ``x y z qx qy
    qz qw`` per pose with its quaternion normalised. ``#`` comments and blank lines skipped; a line
    that is no pose (a stamp that is not finite seconds, a value that is not a finite number, a
    position beyond ``MAX_COORD_M``, a zero quaternion) is refused naming it."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"cannot read trajectory {path}: {err.strerror}") from err
    numbered = [(n, line.strip()) for n, line in enumerate(text.splitlines(), start=1)]
    numbered = [(n, line) for n, line in numbered if line and not line.startswith("#")]
    linenos = [n for n, _ in numbered]
    rows = [line.replace(",", " ").split() for _, line in numbered]
    for lineno, fields in zip(linenos, rows):
        if len(fields) != 8:
            raise InputError(f"{path}:{lineno}: expected 8 TUM fields 't x y z qx qy qz qw', got {len(fields)}")
    stamps: list[int] = []
    for lineno, fields in zip(linenos, rows):
        try:
            stamps.append(_parse_stamp(fields[0]))
        except ValueError as err:
            raise InputError(f"{path}:{lineno}: {err}") from None
    # The checks below run on whole columns; a failing one names its first line.
    try:
        values = np.array([fields[1:] for fields in rows], dtype=np.float64).reshape(-1, 7)
    except ValueError:
        lineno, fields = next((n, f) for n, f in zip(linenos, rows) if not _all_floats(f[1:]))
        raise InputError(f"{path}:{lineno}: x y z qx qy qz qw must be numbers, got {' '.join(fields[1:])}") from None

    def first_bad(bad: np.ndarray) -> tuple[int, list[str]] | None:
        i = np.flatnonzero(bad)
        return (linenos[i[0]], rows[i[0]]) if len(i) else None

    if where := first_bad(~np.all(np.isfinite(values), axis=1)):
        lineno, fields = where
        raise InputError(f"{path}:{lineno}: x y z qx qy qz qw must be finite numbers, got {' '.join(fields[1:])}")
    if where := first_bad(np.any(np.abs(values[:, :3]) > MAX_COORD_M, axis=1)):
        raise InputError(f"{path}:{where[0]}: a position beyond {MAX_COORD_M / 1000:.0f} km is not a robot's pose")
    norms = np.linalg.norm(values[:, 3:], axis=1)
    if where := first_bad(norms < _MIN_QUATERNION_NORM):
        lineno, fields = where
        raise InputError(
            f"{path}:{lineno}: the quaternion {' '.join(fields[4:])} is not a rotation: give qx qy qz qw of "
            "unit length (0 0 0 1: none)"
        )
    values[:, 3:] /= norms[:, None]
    return np.array(stamps, dtype=np.int64), values


def _all_floats(fields: list[str]) -> bool:
    try:
        [float(v) for v in fields]
    except ValueError:
        return False
    return True


def write_kitti(path, poses) -> None:
    """Write a KITTI trajectory: the top 3x4 of each pose, 12 values row-major per line."""
    poses = _as_poses(poses)
    lines = [" ".join(f"{v:.9e}" for v in T[:3, :4].reshape(-1)) + "\n" for T in poses]
    Path(path).write_text("".join(lines))


def interpolate_poses(stamps_ns, poses, query_ns) -> np.ndarray:
    """Poses at ``query_ns`` (int ns): linear in translation, slerp in rotation; clamped at the ends.

    Use it to compare poses taken at different instants of a scan, e.g. KISS-ICP's (the end of
    the sweep) with a ground truth at the header stamp (its start).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = _as_poses(poses)
    if len(stamps) != len(poses) or len(stamps) == 0:
        raise InputError(f"{len(stamps)} stamps for {len(poses)} poses: pass one stamp per pose")
    if np.any(np.diff(stamps) <= 0):
        raise InputError("trajectory stamps must be strictly increasing")
    query = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    # Whole arrays: the bracketing pair of every query, its fraction (0 or 1 outside: clamped), then
    # slerp between the pair's quaternions on the shorter arc.
    if len(stamps) == 1:
        return np.repeat(poses[:1], len(query), axis=0)
    i = np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, len(stamps) - 2)
    a = np.clip((query - stamps[i]).astype(np.float64) / (stamps[i + 1] - stamps[i]).astype(np.float64), 0.0, 1.0)
    quats = np.array([rotation_to_quaternion(T[:3, :3]) for T in poses])
    q0, q1 = quats[i], quats[i + 1]
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0.0, -q1, q1)
    theta = np.arccos(np.minimum(1.0, np.abs(dot)))
    small = theta < 1e-9
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / sin)
    w1 = np.where(small, a, np.sin(a * theta) / sin)
    qa = w0[:, None] * q0 + w1[:, None] * q1
    qa /= np.linalg.norm(qa, axis=1, keepdims=True)
    out = np.tile(np.eye(4), (len(query), 1, 1))
    out[:, :3, :3] = _quaternions_to_rotations(qa)
    out[:, :3, 3] = (1.0 - a)[:, None] * poses[i, :3, 3] + a[:, None] * poses[i + 1, :3, 3]
    return out


def _quaternions_to_rotations(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (qx, qy, qz, qw) to (N, 3, 3) rotation matrices."""
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


def align_umeyama(src_xyz, dst_xyz, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``(R, t, s)`` with ``dst ~= s * R @ src + t`` (Umeyama 1991). ``s = 1`` unless ``with_scale``."""
    src = np.asarray(src_xyz, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst_xyz, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst):
        raise InputError(f"cannot align {len(src)} positions to {len(dst)}: pass matched trajectories")
    if len(src) < 3:
        raise InputError(f"need at least 3 positions to align, got {len(src)}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (xs**2).sum(axis=1).mean()) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def ate_rmse(est_poses, gt_poses) -> float:
    """Absolute trajectory error: translation RMSE (m) after rigid alignment of est onto gt (``evo_ape -a``)."""
    est, gt = _as_poses(est_poses), _as_poses(gt_poses)
    if len(est) != len(gt):
        raise InputError(f"{len(est)} estimated poses for {len(gt)} ground-truth poses: associate them first")
    R, t, _ = align_umeyama(est[:, :3, 3], gt[:, :3, 3])
    err = (est[:, :3, 3] @ R.T + t) - gt[:, :3, 3]
    return float(np.sqrt((err**2).sum(axis=1).mean()))
