from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from datagraph_cli.errors import InputError
from datagraph_cli.io.trajectory import (
    align_umeyama,
    ate_rmse,
    interpolate_poses,
    quaternion_to_rotation,
    read_tum,
    rotation_to_quaternion,
    write_kitti,
    write_tum,
)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_to_rotation(q / np.linalg.norm(q))


def _random_poses(rng: np.random.Generator, m: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (m, 1, 1))
    for T in poses:
        T[:3, :3] = _random_rotation(rng)
        T[:3, 3] = rng.normal(scale=10.0, size=3)
    return poses


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_quaternion_round_trip(q):
    R = quaternion_to_rotation(q)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q2 = rotation_to_quaternion(R)
    qn = np.asarray(q) / np.linalg.norm(q)
    assert abs(abs(np.dot(q2, qn)) - 1.0) < 1e-9  # same rotation up to sign
    assert q2[3] >= 0.0
    assert np.allclose(quaternion_to_rotation(q2), R, atol=1e-12)


def test_quaternion_known_values():
    assert np.allclose(rotation_to_quaternion(np.eye(3)), (0, 0, 0, 1))
    # 90 deg about z: scalar-last (0, 0, sin45, cos45)
    assert np.allclose(rotation_to_quaternion(_rot_z(np.pi / 2)), (0, 0, np.sqrt(0.5), np.sqrt(0.5)))
    # 180 deg about x (trace = -1 branch)
    assert np.allclose(rotation_to_quaternion(np.diag([1.0, -1.0, -1.0])), (1, 0, 0, 0))


def test_tum_round_trip_keeps_nanoseconds(tmp_path):
    rng = np.random.default_rng(0)
    poses = _random_poses(rng, 20)
    stamps = np.array([1_700_000_000_123_456_789 + i * 100_000_001 for i in range(20)], dtype=np.int64)
    path = tmp_path / "t.tum"
    write_tum(path, stamps, poses)
    first = path.read_text().splitlines()[0].split()
    assert first[0] == "1700000000.123456789"
    assert len(first) == 8
    stamps2, poses2 = read_tum(path)
    assert stamps2.dtype == np.int64
    assert np.array_equal(stamps2, stamps)
    assert np.allclose(poses2, poses, atol=1e-8)


def test_tum_small_and_zero_stamps(tmp_path):
    path = tmp_path / "t.tum"
    write_tum(path, [0, 5, 1_000_000_000], np.tile(np.eye(4), (3, 1, 1)))
    assert [line.split()[0] for line in path.read_text().splitlines()] == ["0.000000000", "0.000000005", "1.000000000"]
    assert read_tum(path)[0].tolist() == [0, 5, 1_000_000_000]


def test_read_tum_accepts_comments_and_short_stamps(tmp_path):
    path = tmp_path / "t.tum"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n\n12.5 1 2 3 0 0 0 1\n")
    stamps, poses = read_tum(path)
    assert stamps.tolist() == [12_500_000_000]
    assert np.allclose(poses[0][:3, 3], [1, 2, 3])


def test_read_tum_rejects_bad_lines(tmp_path):
    path = tmp_path / "t.tum"
    path.write_text("1.0 1 2 3 0 0 1\n")
    with pytest.raises(InputError, match="8 TUM fields"):
        read_tum(path)
    with pytest.raises(InputError):
        read_tum(tmp_path / "missing.tum")


@pytest.mark.parametrize(
    "line, message",
    [
        ("1e30 1 2 3 0 0 0 1", "timestamp '1e30' is out of range"),
        ("NaN 1 2 3 0 0 0 1", "bad TUM timestamp 'NaN'"),
        ("Infinity 1 2 3 0 0 0 1", "bad TUM timestamp 'Infinity'"),
        ("1.0 NaN 2 3 0 0 0 1", "x y z qx qy qz qw must be finite numbers"),
        ("1.0 1 two 3 0 0 0 1", "x y z qx qy qz qw must be numbers, got 1 two 3 0 0 0 1"),
        ("9223372036.854775808 1 2 3 0 0 0 1", "is out of range"),
        ("1.0 1 2 3 0 0 inf 1", "x y z qx qy qz qw must be finite numbers"),
        ("1.0 1e308 2 3 0 0 0 1", "a position beyond 10000 km"),
        ("1.0 1 2 3 0 0 0 0", "the quaternion 0 0 0 0 is not a rotation"),
    ],
)
def test_read_tum_refuses_values_no_pose_has_naming_the_line(tmp_path, line, message):
    # Before: OverflowError, ValueError, a silent NaN pose (LinAlgError or everything scored 0 downstream).
    path = tmp_path / "t.tum"
    path.write_text(f"0.5 0 0 0 0 0 0 1\n{line}\n")
    with pytest.raises(InputError) as err:
        read_tum(path)
    assert str(err.value).startswith(f"{path}:2: ") and message in str(err.value), err.value


@pytest.mark.parametrize(
    "text, ns",
    [
        ("1700000000.123456789", 1_700_000_000_123_456_789),
        ("1700000000.5", 1_700_000_000_500_000_000),
        ("12", 12_000_000_000),
        ("1.5e3", 1_500_000_000_000),
        ("-1.25", -1_250_000_000),
        ("0.0000000015", 2),  # beyond nanoseconds: rounded half to even, as Decimal does
        ("9223372036.854775807", 2**63 - 1),
    ],
)
def test_stamps_read_exactly_in_every_form(tmp_path, text, ns):
    path = tmp_path / "t.tum"
    path.write_text(f"{text} 0 0 0 0 0 0 1\n")
    assert read_tum(path)[0].tolist() == [ns]


def test_write_tum_requires_matching_lengths(tmp_path):
    with pytest.raises(InputError):
        write_tum(tmp_path / "t.tum", [1, 2], np.tile(np.eye(4), (3, 1, 1)))


def test_kitti_layout(tmp_path):
    rng = np.random.default_rng(1)
    poses = _random_poses(rng, 5)
    path = tmp_path / "k.txt"
    write_kitti(path, poses)
    rows = np.loadtxt(path)
    assert rows.shape == (5, 12)
    assert np.allclose(rows.reshape(5, 3, 4), poses[:, :3, :4])


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_transform(with_scale):
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 3))
    R_true = _random_rotation(rng)
    t_true = np.array([1.0, -2.0, 3.0])
    s_true = 1.7 if with_scale else 1.0
    dst = s_true * src @ R_true.T + t_true
    R, t, s = align_umeyama(src, dst, with_scale=with_scale)
    assert np.allclose(R, R_true, atol=1e-9)
    assert np.allclose(t, t_true, atol=1e-9)
    assert s == pytest.approx(s_true)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: best proper rotation, not a reflection
    R, _, _ = align_umeyama(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ate_is_zero_for_a_rigidly_moved_copy():
    rng = np.random.default_rng(4)
    gt = _random_poses(rng, 40)
    G = np.eye(4)
    G[:3, :3] = _random_rotation(rng)
    G[:3, 3] = [5.0, -3.0, 2.0]
    est = G @ gt
    assert ate_rmse(est, gt) < 1e-9


def test_ate_measures_translation_error():
    # a straight line with a lateral +-0.1 m zig-zag (pattern + - - +, uncorrelated with x, zero mean):
    # no rigid motion can remove it, so the RMSE is exactly 0.1 m
    gt = np.tile(np.eye(4), (100, 1, 1))
    gt[:, 0, 3] = np.arange(100) * 0.5
    est = gt.copy()
    est[:, 1, 3] = np.where(np.isin(np.arange(100) % 4, (0, 3)), 0.1, -0.1)
    assert ate_rmse(est, gt) == pytest.approx(0.1, rel=1e-6)
    # a scaled estimate is NOT forgiven (SE(3), not Sim(3))
    est2 = gt.copy()
    est2[:, :3, 3] *= 1.1
    assert ate_rmse(est2, gt) > 0.5


def test_ate_rejects_mismatched_lengths():
    with pytest.raises(InputError):
        ate_rmse(np.tile(np.eye(4), (3, 1, 1)), np.tile(np.eye(4), (4, 1, 1)))


def test_interpolate_poses_midpoint_and_clamping():
    a = np.eye(4)
    b = np.eye(4)
    b[:3, :3] = _rot_z(np.pi / 2)
    b[:3, 3] = [2.0, 0.0, 0.0]
    poses = np.array([a, b])
    out = interpolate_poses([100, 200], poses, [50, 100, 150, 200, 250])
    assert np.allclose(out[0], a) and np.allclose(out[1], a)
    assert np.allclose(out[2][:3, 3], [1.0, 0.0, 0.0])
    assert np.allclose(out[2][:3, :3], _rot_z(np.pi / 4))
    assert np.allclose(out[3], b) and np.allclose(out[4], b)
    with pytest.raises(InputError):
        interpolate_poses([200, 100], poses, [150])


def test_write_tum_has_no_negative_zero(tmp_path):
    T = np.eye(4)
    T[0, 3] = -1e-13
    write_tum(tmp_path / "t.tum", [1], T[None])
    assert "-0.000000000" not in (tmp_path / "t.tum").read_text()
