"""The simulated lidars: spinning sensors cast against the building (``sim.raycast``), and their
PointCloud2 messages in the layouts their drivers publish.

Two families (``SENSORS``):

* ``vlp16``: a Velodyne VLP-16-like sensor, 16 lasers fired one after another (2.3 us apart) in each
  of ``columns`` firings per revolution, a random azimuth phase per scan; the Velodyne driver's dense
  cloud (x, y, z, intensity float32, ring uint16, ``time`` float32 seconds: 22-byte points). The
  sample log's sensor.
* ``os-32``, ``os-64``, ``os-128``: Ouster-like sensors, 32/64/128 beams over 45 degrees firing
  together in each of 512, 1024 or 2048 columns, the frame starting behind the sensor; the ouster-ros
  driver's organised cloud (rings x columns, 48-byte points: x, y, z, intensity float32, ``t``
  uint32 ns, reflectivity, ring, ambient uint16, range uint32 mm), a no-return as a zero point.

What makes them imperfect, as real sensors are (per the shared notes on simulated-lidar pitfalls):
every point fired at its own time with the sensor pose interpolated at that time (motion distortion;
the platform's vibration is ``sim.drive.SensorMotion``'s), each beam a little off its calibrated
direction (``angle_noise_deg``), each column's azimuth off the encoder's reading
(``azimuth_jitter_deg``), range noise (``range_noise``), and returns lost (``dropout``; beyond
``max_range`` or nearer than ``min_range`` none come back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datagraph_cli.sim.drive import SensorMotion, rotations
from datagraph_cli.sim.raycast import RayCaster


@dataclass(frozen=True)
class SensorModel:
    """A lidar's beams and how it publishes them."""

    key: str
    name: str
    elevations_deg: tuple[float, ...]  # per laser, in firing order (Ouster: ring order, top first)
    family: str  # "velodyne" | "ouster"
    topic: str
    frame_id: str
    rate_hz: float  # default revolutions per second
    columns: int  # default firings (columns) per revolution
    column_choices: tuple[int, ...] = ()  # the column counts it offers (empty: any)
    range_noise: float = 0.015  # m, 1 sigma

    @property
    def rings(self) -> int:
        return len(self.elevations_deg)


def _ouster(beams: int) -> SensorModel:
    elev = tuple(float(e) for e in np.linspace(22.5, -22.5, beams))
    return SensorModel(
        f"os-{beams}",
        f"Ouster-like {beams}-beam",
        elev,
        "ouster",
        "/ouster/points",
        "os_lidar",
        10.0,
        1024,
        (512, 1024, 2048),
        0.02,
    )


_VLP16_ELEV = (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15)
SENSORS: dict[str, SensorModel] = {
    "vlp16": SensorModel(
        "vlp16",
        "VLP-16-like",
        tuple(float(e) for e in _VLP16_ELEV),
        "velodyne",
        "/velodyne_points",
        "velodyne",
        5.0,
        150,
    ),
    **{f"os-{b}": _ouster(b) for b in (32, 64, 128)},
}
TOPIC = SENSORS["vlp16"].topic
FRAME_ID = SENSORS["vlp16"].frame_id
_FIRING_US = 2.304  # a VLP-16 fires its lasers one after another


@dataclass(frozen=True)
class Lidar:
    """One sensor as simulated: its model (``SENSORS``), scan pattern and imperfections."""

    rate_hz: float = 5.0
    columns: int = 150  # firings per revolution
    max_range: float = 100.0
    min_range: float = 0.3
    range_noise: float = 0.015  # m, 1 sigma
    angle_noise_deg: float = 0.03  # 1 sigma, azimuth and elevation, per point
    azimuth_jitter_deg: float = 0.0  # 1 sigma, per column: where the head points vs the encoder's reading
    dropout: float = 0.0  # share of returns lost
    model: str = "vlp16"

    @property
    def sensor(self) -> SensorModel:
        return SENSORS[self.model]

    @property
    def point_step(self) -> int:
        return _DTYPES[self.sensor.family].itemsize


_VELODYNE_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "ring", "time"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
        "offsets": [0, 4, 8, 12, 16, 18],
        "itemsize": 22,
    }
)
_OUSTER_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
        "itemsize": 48,
    }
)
_DTYPES = {"velodyne": _VELODYNE_DTYPE, "ouster": _OUSTER_DTYPE}
_DATATYPE = {"f4": 7, "u4": 6, "u2": 4}  # sensor_msgs/PointField codes


# The definitions a ROS 2 message with a std_msgs/Header carries after its own (the MCAP schema text).
HEADER_MSGDEFS = """\
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

POINTCLOUD2_MSGDEF = (
    """\
# This message holds a collection of N-dimensional points
std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
"""
    + HEADER_MSGDEFS
    + """================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""
)


def pointcloud2_message(stamp_ns: int, frame_id: str, cloud: np.ndarray) -> dict:
    """A little-endian ``sensor_msgs/msg/PointCloud2`` (as a dict for the ROS 2 encoder) of a cloud in
    one of the drivers' layouts: a 1-D cloud is dense (height 1), a 2-D one organised (rings x columns,
    no-returns as zero points)."""
    height, width = (1, len(cloud)) if cloud.ndim == 1 else cloud.shape
    fields = cloud.dtype.fields or {}
    step = cloud.dtype.itemsize
    return {
        "header": {
            "stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000},
            "frame_id": frame_id,
        },
        "height": height,
        "width": width,
        "fields": [
            {"name": n, "offset": off, "datatype": _DATATYPE[dt.str[1:]], "count": 1}
            for n, (dt, off) in ((n, fields[n][:2]) for n in cloud.dtype.names or ())
        ],
        "is_bigendian": False,
        "point_step": step,
        "row_step": step * width,
        "data": cloud.tobytes(),
        "is_dense": cloud.ndim == 1,
    }


def _directions(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def scan_points(
    caster: RayCaster, motion: SensorMotion, lidar: Lidar, t0: float, rng: np.random.Generator
) -> np.ndarray:
    """One revolution starting at drive time ``t0``, each point in the sensor frame at its fire time:
    a structured array in the sensor's driver layout (Velodyne: the returns; Ouster: rings x columns)."""
    if lidar.sensor.family == "ouster":
        return _ouster_scan(caster, motion, lidar, t0, rng)
    return _velodyne_scan(caster, motion, lidar, t0, rng)


def _velodyne_scan(
    caster: RayCaster, motion: SensorMotion, lidar: Lidar, t0: float, rng: np.random.Generator
) -> np.ndarray:
    """A VLP-16-like revolution: a random phase, the lasers fired one after another in each column."""
    sensor = lidar.sensor
    n_laser = sensor.rings
    elev = np.array(sensor.elevations_deg)
    period = 1.0 / lidar.rate_hz
    cols = lidar.columns
    phase = rng.uniform(0, 2 * np.pi)
    col = np.repeat(np.arange(cols), n_laser)
    laser = np.tile(np.arange(n_laser), cols)
    rel_t = col * (period / cols) + laser * _FIRING_US * 1e-6
    # nominal (reported) directions: the head spins clockwise seen from above
    az = phase - 2 * np.pi * col / cols
    el = np.radians(elev[laser])
    nominal = _directions(az, el)
    # the true beam deviates a little from the calibrated one
    sig = math.radians(lidar.angle_noise_deg)
    az_t = az + rng.normal(0, sig, len(az))
    el_t = el + rng.normal(0, sig, len(el))
    if lidar.azimuth_jitter_deg:
        az_t = az_t + rng.normal(0, math.radians(lidar.azimuth_jitter_deg), cols)[col]
    true_local = _directions(az_t, el_t)
    # the sensor pose at every firing: real motion distortion
    pos, yaw, pitch, roll = motion.at(t0 + rel_t)
    R = rotations(yaw, pitch, roll)
    dirs = np.einsum("nij,nj->ni", R, true_local)
    rng_true, inten = caster.cast(pos, dirs, lidar.max_range)
    meas = rng_true + rng.normal(0, lidar.range_noise, len(rng_true))
    ok = np.isfinite(rng_true) & (meas >= lidar.min_range) & (meas <= lidar.max_range)
    if lidar.dropout:
        ok &= rng.random(len(ok)) >= lidar.dropout
    pts = nominal[ok] * meas[ok, None]
    cloud = np.empty(int(ok.sum()), dtype=_VELODYNE_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    cloud["intensity"] = np.clip(inten[ok] + rng.integers(-2, 3, int(ok.sum())), 0, 255)
    cloud["ring"] = np.argsort(np.argsort(elev)).astype(np.uint16)[laser[ok]]  # ring 0: the lowest beam
    cloud["time"] = rel_t[ok]
    return cloud


def _ouster_scan(
    caster: RayCaster, motion: SensorMotion, lidar: Lidar, t0: float, rng: np.random.Generator
) -> np.ndarray:
    """An Ouster-like frame: every beam of a column fired at once, the columns starting behind the
    sensor and sweeping clockwise seen from above; an organised rings x columns cloud."""
    sensor = lidar.sensor
    rings, cols = sensor.rings, lidar.columns
    period_ns = 1e9 / lidar.rate_hz
    col_t_ns = np.round(np.arange(cols) * period_ns / cols).astype(np.uint32)
    az_col = np.pi - 2 * np.pi * np.arange(cols) / cols
    az = np.broadcast_to(az_col, (rings, cols)).ravel()
    el = np.broadcast_to(np.radians(np.array(sensor.elevations_deg))[:, None], (rings, cols)).ravel()
    nominal = _directions(az, el)
    sig = math.radians(lidar.angle_noise_deg)
    az_t = az + rng.normal(0, sig, az.size)
    el_t = el + rng.normal(0, sig, el.size)
    if lidar.azimuth_jitter_deg:
        az_t = az_t + np.tile(rng.normal(0, math.radians(lidar.azimuth_jitter_deg), cols), rings)
    true_local = _directions(az_t, el_t)
    # one pose per column (its beams fire together)
    pos, yaw, pitch, roll = motion.at(t0 + col_t_ns / 1e9)
    R = rotations(yaw, pitch, roll)
    col = np.tile(np.arange(cols), rings)
    dirs = np.einsum("nij,nj->ni", R[col], true_local)
    rng_true, inten = caster.cast(pos[col], dirs, lidar.max_range)
    meas = rng_true + rng.normal(0, lidar.range_noise, rng_true.size)
    ok = np.isfinite(rng_true) & (meas >= lidar.min_range) & (meas <= lidar.max_range)
    if lidar.dropout:
        ok &= rng.random(ok.size) >= lidar.dropout
    meas = np.where(ok, meas, 0.0)
    pts = nominal * meas[:, None]
    cloud = np.zeros(rings * cols, dtype=_OUSTER_DTYPE)
    cloud["x"], cloud["y"], cloud["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    signal = np.clip(inten * 4 + rng.integers(-8, 9, inten.size), 0, 1023)
    cloud["intensity"] = np.where(ok, signal, 0)
    cloud["reflectivity"] = np.where(ok, np.clip(inten, 0, 255), 0)
    cloud["t"] = np.tile(col_t_ns, rings)
    cloud["ring"] = np.repeat(np.arange(rings, dtype=np.uint16), cols)
    cloud["ambient"] = rng.integers(20, 60, rings * cols)
    cloud["range"] = np.round(meas * 1000).astype(np.uint32)
    return cloud.reshape(rings, cols)
