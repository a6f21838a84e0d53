"""Shared pieces of the robustness corpus: a synthetic lidar drive, real logs, built stores, the CLI.

The scene is a 30 x 8 x 3 m hall with pillars and boxes (clutter, so ICP has something to lock
onto), scanned by a 16-beam lidar ray-cast against axis-aligned boxes while the sensor drives
along x. Each scan has a random azimuth phase and small range noise (see lidar-facts.md).
Logs are written with the real mcap / rosbags writers (tests/logwriters.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # logwriters

from logwriters import write_ros2_mcap  # noqa: E402,F401 - re-exported to the robustness tests

CLI = [sys.executable, "-m", "datagraph_cli"]
TOPIC = "/lidar/points"
STAMP0 = 1_700_000_000_000_000_000
PERIOD_S = 0.1
# Fast KISS-ICP settings for the synthetic hall (a few ms per scan).
BUILD_OPTS = ["--voxel-size", "0.5", "--max-range", "30", "--min-range", "0.4", "--node-spacing", "2.5", "-q"]

# Axis-aligned boxes (xmin, ymin, zmin, xmax, ymax, zmax); the first is the hall, seen from inside.
HALL = (-5.0, -4.0, -1.0, 25.0, 4.0, 2.0)
CLUTTER = [
    (1.0, 2.5, -1.0, 1.6, 3.1, 2.0),  # pillars
    (6.0, -3.2, -1.0, 6.6, -2.6, 2.0),
    (11.0, 2.2, -1.0, 11.5, 2.7, 2.0),
    (16.0, -3.0, -1.0, 16.8, -2.2, 2.0),
    (21.0, 2.0, -1.0, 21.6, 2.6, 2.0),
    (3.0, -3.5, -1.0, 4.2, -2.5, -0.2),  # boxes and a table-high crate
    (8.5, 1.5, -1.0, 9.7, 3.0, 0.0),
    (13.5, -3.8, -1.0, 14.5, -2.0, 0.6),
    (18.5, 1.0, -1.0, 19.3, 3.5, -0.3),
    (-3.0, -1.0, -1.0, -2.0, 1.0, 0.5),
]


def _cast(origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Distance along each ray to the first surface (hall walls from inside, clutter from outside)."""
    inv = 1.0 / np.where(dirs == 0, 1e-12, dirs)
    lo, hi = np.array(HALL[:3]), np.array(HALL[3:])
    t1, t2 = (lo - origin) * inv, (hi - origin) * inv
    best = np.maximum(t1, t2).min(axis=1)  # exit of the hall
    for box in CLUTTER:
        lo, hi = np.array(box[:3]), np.array(box[3:])
        t1, t2 = (lo - origin) * inv, (hi - origin) * inv
        near, far = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
        hit = (near <= far) & (near > 0)
        best = np.where(hit & (near < best), near, best)
    return best


def hall_scan(
    x: float, y: float = 0.0, yaw: float = 0.0, *, seed: int = 0, columns: int = 360, beams: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """One scan from sensor position (x, y, 0) with heading yaw: points in the sensor frame, times 0..0.1 s."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi / columns)
    az = phase + np.arange(columns) * 2 * np.pi / columns
    el = np.deg2rad(np.linspace(-15, 15, beams))
    A, E = np.meshgrid(az, el)
    A = A + rng.normal(0, 1e-3, A.shape)
    local = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    dist = _cast(np.array([x, y, 0.0]), local @ R.T)
    dist = dist + rng.normal(0, 0.01, dist.shape)
    pts = local * dist[:, None]
    times = np.tile(np.arange(columns) / columns * PERIOD_S, beams)
    keep = dist < 28.0
    return pts[keep], times[keep]


def drive(n: int = 40, step: float = 0.4, seed: int = 0) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``n`` scans along the hall (x from 0, ``step`` m apart, slight weave), as logwriters scans."""
    out = []
    for k in range(n):
        x = (k * step) % 20.0
        pts, times = hall_scan(x, 0.3 * np.sin(k / 7.0), 0.05 * np.sin(k / 5.0), seed=seed * 100_000 + k)
        out.append((STAMP0 + int(round(k * PERIOD_S * 1e9)), pts, times))
    return out


def run_cli(
    *args, env: dict | None = None, timeout: float = 120, cwd: Path | None = None, width: int | None = None
) -> subprocess.CompletedProcess:
    """The real CLI in a subprocess, with no LMM settings leaking in from the environment."""
    return subprocess.run(
        [*CLI, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=clean_env(env, width=width),
        cwd=cwd,
    )


def clean_env(extra: dict | None = None, *, width: int | None = None) -> dict:
    """The environment without LMM settings or proxies. ``width`` sets COLUMNS; None leaves rich at
    its non-terminal default of 80 columns, so every test also checks that messages are not wrapped."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("DATAGRAPH_", "OPENAI_")) and k.upper() not in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY")
    }
    env.pop("COLUMNS", None)
    if width is not None:
        env["COLUMNS"] = str(width)
    env.update({"NO_COLOR": "1", "TERM": "dumb"})
    env.update(extra or {})
    return env


def assert_error(proc: subprocess.CompletedProcess, code: int, *words: str) -> str:
    """Exit ``code``, exactly one ``error: ...`` line on stderr containing ``words``, no traceback."""
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    line = errors[0]
    for w in words:
        assert w.lower() in line.lower(), (w, line)
    return line


def leftovers(folder: Path) -> list[str]:
    """Temporary build folders (``.NAME.tmp-PID``, ``.NAME.old-PID``) left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name)


def star_store(root, n: int, clouds: int | None = None):
    """A store of ``n`` nodes on a 1 m grid, every node joined to node 0; the first ``clouds`` nodes
    (default: all) with a 30-point cloud."""
    from datagraph_cli.io.ply import write_ply

    (root / "nodes").mkdir(parents=True)
    side = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(0)
    nodes = []
    for i in range(n):
        x, y = float(i % side), float(i // side)
        if clouds is None or i < clouds:
            pts = np.array([x, y, 0.0]) + rng.uniform(-0.4, 0.4, (30, 3))
            write_ply(root / "nodes" / f"{i}.ply", pts)
        nodes.append(
            {
                "id": i,
                "position": [x, y, 0.0],
                "orientation": [0, 0, 0, 1],
                "time_range": [i, i + 1],
                "scans": 1,
                "points": 30,
                "ply": f"nodes/{i}.ply",
            }
        )
    edges = [{"source": 0, "target": i, "distance_m": 1.0, "kind": "traversed"} for i in range(1, n)]
    graph = {"directed": False, "multigraph": False, "graph": {"format_version": 1}, "nodes": nodes, "edges": edges}
    (root / "graph.json").write_text(json.dumps(graph))
    return root
