"""KISS-ICP behind one module: the only place in datagraph that imports ``kiss_icp``.

What the build takes from KISS-ICP:

* ``voxel_downsample``: its voxel-grid downsampling (the public ``kiss_icp.voxelization``);
* ``KissCore``: its odometry, ``KissICP.register_frame`` step for step (``Odometry`` guards it);
* ``PointMap`` and ``Aligner``: its voxel hash map and point-to-map ICP (the loop closer verifies a
  candidate closure with them);
* ``settings`` and ``kiss_config``: its configuration, as its ``KISSConfig`` spells it.

Its public classes convert a scan between numpy and C++ at every step (six copies a scan through
``register_frame``) and import its config module (pydantic-settings, ~55 ms a build; bench/RESULTS.md),
so ``KissCore``, ``PointMap`` and ``Aligner`` drive its pybind module ``kiss_icp_pybind`` the way those
classes do. That module's names are private (underscored) and may change in any release: ``binding()``
checks every name used here against the installed kiss-icp before the first use and raises
``KissICPVersionError``, naming the supported versions, when one is missing.
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from datagraph_cli.errors import DatagraphError

SUPPORTED = ">=1.3,<2"  # the versions datagraph is tested with (pyproject.toml pins the same)

# Every name of the binding used here, with the methods used of it (tests/test_kiss.py checks them).
BINDING_NAMES: dict[str, tuple[str, ...]] = {
    "_Vector3dVector": (),
    "_voxel_down_sample": (),
    "_Preprocessor": ("_preprocess",),
    "_VoxelHashMap": ("_update", "_add_points"),
    "_Registration": ("_align_points_to_map",),
    "_AdaptiveThreshold": ("_compute_threshold", "_update_model_deviation"),
}

# KISS-ICP's defaults for the settings OdometryConfig does not expose (kiss_icp/config/config.py, 1.x);
# tests/test_odometry.py checks them against the installed package.
REGISTRATION_DEFAULTS = {"max_num_iterations": 500, "convergence_criterion": 0.0001}
THRESHOLD_DEFAULTS = {"fixed_threshold": None, "initial_threshold": 2.0, "min_motion_th": 0.1}


class KissICPVersionError(DatagraphError):
    """The installed kiss-icp lacks a part of its binding that datagraph drives."""


def installed_version() -> str:
    try:
        return version("kiss-icp")
    except PackageNotFoundError:
        return "not installed"


def check_binding(module: Any) -> None:
    """Raise KissICPVersionError unless ``module`` has every name (and method) in ``BINDING_NAMES``."""
    for name, methods in BINDING_NAMES.items():
        missing = (
            name
            if not hasattr(module, name)
            else next((f"{name}.{m}" for m in methods if not hasattr(getattr(module, name), m)), None)
        )
        if missing is not None:
            raise KissICPVersionError(
                f"kiss-icp {installed_version()} is not supported: its binding has no `{missing}`; datagraph "
                f"drives kiss-icp{SUPPORTED}: pip install 'kiss-icp{SUPPORTED}'"
            )


@cache
def binding() -> Any:
    """``kiss_icp.pybind.kiss_icp_pybind``, checked once against ``BINDING_NAMES``."""
    try:
        from kiss_icp.pybind import kiss_icp_pybind
    except ImportError as exc:
        raise KissICPVersionError(
            f"kiss-icp cannot be imported ({exc}); datagraph needs kiss-icp{SUPPORTED}: "
            f"pip install 'kiss-icp{SUPPORTED}'"
        ) from None
    check_binding(kiss_icp_pybind)
    return kiss_icp_pybind


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first one seen): cheap, deterministic, keeps real samples.

    KISS-ICP's C++ hash grid (the one it downsamples scans with): one pass, no sort, so cheaper than
    a numpy ``unique`` on this hot path. The order of the result is the grid's, fixed for an input.
    """
    if len(points) == 0:
        return points
    binding()  # checked before its public wrapper calls into it
    from kiss_icp.voxelization import voxel_down_sample

    return voxel_down_sample(np.ascontiguousarray(points, dtype=np.float64), float(voxel))


# -- configuration


def settings(
    *,
    voxel_size: float,
    max_range: float,
    min_range: float,
    deskew: bool,
    max_points_per_voxel: int,
    max_threads: int,
) -> dict[str, dict[str, Any]]:
    """KISS-ICP's whole configuration, as its ``KISSConfig.model_dump()`` gives it, without importing
    its config module (pydantic-settings, which a build does not otherwise need)."""
    return {
        "data": {"max_range": max_range, "min_range": min_range, "deskew": deskew},
        "registration": {**REGISTRATION_DEFAULTS, "max_num_threads": max_threads},
        "mapping": {"voxel_size": voxel_size, "max_points_per_voxel": max_points_per_voxel},
        "adaptive_threshold": dict(THRESHOLD_DEFAULTS),
    }


def kiss_config(values: dict[str, dict[str, Any]]) -> Any:
    """KISS-ICP's own ``KISSConfig`` with ``values`` (as ``settings`` gives them): what
    ``kiss_icp.kiss_icp.KissICP`` takes."""
    from kiss_icp.config import load_config

    cfg = load_config(None)
    for section, items in values.items():
        for key, value in items.items():
            setattr(getattr(cfg, section), key, value)
    return cfg


# -- odometry


class KissCore:
    """``kiss_icp.kiss_icp.KissICP.register_frame``, step for step, on KISS-ICP's own C++ core.

    Here the scan is copied in once and stays C++ from the preprocessor (deskew unless ``times`` is
    None, range crop) through the voxel grids, the ICP and the map update; the cropped frame comes back
    as a view. The same calls in the same order, so the same poses (tests/test_odometry.py compares
    with KissICP).
    """

    def __init__(self, settings: dict[str, dict[str, Any]]) -> None:
        """``settings``: KISS-ICP's configuration, as ``settings()`` gives it."""
        kiss = self._kiss = binding()
        data, mapping, reg = settings["data"], settings["mapping"], settings["registration"]
        threshold = settings["adaptive_threshold"]
        self.voxel = mapping["voxel_size"]
        self.preprocessor = kiss._Preprocessor(
            data["max_range"], data["min_range"], data["deskew"], reg["max_num_threads"]
        )
        self.local_map = kiss._VoxelHashMap(
            voxel_size=mapping["voxel_size"],
            max_distance=data["max_range"],
            max_points_per_voxel=mapping["max_points_per_voxel"],
        )
        self.registration = kiss._Registration(
            max_num_iterations=reg["max_num_iterations"],
            convergence_criterion=reg["convergence_criterion"],
            max_num_threads=reg["max_num_threads"],
        )
        self.threshold = kiss._AdaptiveThreshold(
            initial_threshold=threshold["initial_threshold"],
            min_motion_th=threshold["min_motion_th"],
            max_range=data["max_range"],
        )
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)
        self.last_deviation = np.eye(4)

    def register_frame(self, points: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        """Register an (N,3) float64 scan (deskewed with ``times`` unless None); returns the deskewed
        scan cropped to the range limits, in the sensor frame at the new ``last_pose``."""
        frame = self.preprocess(points, times, self.last_delta)
        fine, guess = self.map_points(frame), self.prediction()
        self.update(fine, self.align(fine, guess), guess)
        return np.asarray(frame)

    # register_frame's steps, for a caller that deskews a scan again before the map takes it

    def preprocess(self, points: np.ndarray, times: np.ndarray | None, motion: np.ndarray) -> Any:
        """The scan deskewed with ``motion`` (4x4, the scan's start to its end) unless ``times`` is None,
        and cropped to the range limits: a C++ point vector."""
        kiss = self._kiss
        return self.preprocessor._preprocess(
            kiss._Vector3dVector(points), _NO_TIMES if times is None else times, motion
        )

    def prediction(self) -> np.ndarray:
        """The constant-velocity guess of the next pose: the last motion once more."""
        return self.last_pose @ self.last_delta

    def map_points(self, frame: Any) -> Any:
        """``frame`` (``preprocess``'s) downsampled to what the map keeps."""
        return self._kiss._voxel_down_sample(frame, self.voxel * 0.5)

    def align(self, fine: Any, initial_guess: np.ndarray) -> np.ndarray:
        """The pose that puts ``fine`` (``map_points``') onto the local map, from ``initial_guess``."""
        source = self._kiss._voxel_down_sample(fine, self.voxel * 1.5)  # what ICP aligns
        sigma = self.threshold._compute_threshold()
        return np.asarray(
            self.registration._align_points_to_map(
                points=source,
                voxel_map=self.local_map,
                initial_guess=initial_guess,
                max_correspondance_distance=3 * sigma,
                kernel=sigma,
            )
        )

    def update(self, fine: Any, pose: np.ndarray, prediction: np.ndarray) -> None:
        """Take ``fine`` (``map_points``') registered at ``pose``, predicted at ``prediction``: the
        threshold's model deviation, the map and the motion."""
        self.last_deviation = np.linalg.inv(prediction) @ pose
        self.threshold._update_model_deviation(model_deviation=self.last_deviation)
        self.local_map._update(fine, pose)
        self.last_delta = np.linalg.inv(self.last_pose) @ pose
        self.last_pose = pose


_NO_TIMES = np.array([])


# -- registration of one cloud onto another (loop closure's verification)


class PointMap:
    """``points`` (N,3) in KISS-ICP's voxel hash map (``voxel`` m, up to ``max_points_per_voxel`` a
    voxel, no range limit): the target ``Aligner`` registers other clouds onto."""

    def __init__(self, points: np.ndarray, voxel: float, max_points_per_voxel: int) -> None:
        kiss = binding()
        self.voxels = kiss._VoxelHashMap(voxel_size=voxel, max_distance=1e4, max_points_per_voxel=max_points_per_voxel)
        self.voxels._add_points(kiss._Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


class Aligner:
    """KISS-ICP's point-to-map ICP (its robust kernel, its TBB threads)."""

    def __init__(self, max_iterations: int, convergence: float, max_threads: int = 0) -> None:
        self._kiss = binding()
        self._registration = self._kiss._Registration(max_iterations, convergence, max_threads)

    def align(
        self,
        points: np.ndarray,
        voxel: float,
        target: PointMap,
        initial_guess: np.ndarray,
        max_distance: float,
        kernel: float,
    ) -> np.ndarray:
        """The pose (4x4) that puts ``points``, downsampled to ``voxel`` m, onto ``target``, from
        ``initial_guess``."""
        kiss = self._kiss
        source = kiss._voxel_down_sample(
            kiss._Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)), float(voxel)
        )
        return self._registration._align_points_to_map(
            points=source,
            voxel_map=target.voxels,
            initial_guess=initial_guess,
            max_correspondance_distance=max_distance,
            kernel=kernel,
        )
