"""Camera keyframes: build time with a 10 Hz camera beside the lidar against the lidar-only build of the
same log, and peak RSS on a log 3x longer (issue 28's targets: <= 1.1x; RSS independent of length).

    .venv/bin/python bench/bench_camera.py [--runs 2]

The logs: ``simulate --camera`` (6 rooms, seed 3; 1 and 3 laps) renders its camera at 2 Hz, 320 x 240
(ray casting costs ~0.3 s a frame). For a 10 Hz, 640 x 480 camera, the benchmark remuxes each log
with every 0.1 s a frame made from the nearest rendered one, upscaled to 640 x 480 and shifted by a
few pixels (so that no two JPEGs are alike): the decoding, sharpness and spooling cost of a 10 Hz
VGA camera, on the simulator's pictures (each keeping its frame_id, so that /tf_static gives the
camera's extrinsic and the calibrated keyframe choice runs, as on the simulator's own logs). Each build
runs in a fresh process (``common.run_measured``); with and without camera alternate, the best of
``--runs`` is kept; on a loaded machine read the CPU-time rows.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CACHE, DATAGRAPH, cached_log, machine, run_measured, table  # noqa: E402

TARGET_TIME = 1.1
TARGET_RSS = 1.2
RATE_HZ = 10.0
TOPIC = "/camera/front/image/compressed"


def remux_10hz(src: Path) -> Path:
    """``src`` with its 2 Hz camera replaced by a 10 Hz 640 x 480 one (see the module), cached."""
    out = CACHE / f"{src.stem}_cam10hz_tf.mcap"  # the images keep their frame_id
    if out.exists():
        return out
    import numpy as np
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from PIL import Image, ImageChops
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    frames: list[tuple[int, bytes]] = []
    tmp = out.with_name("tmp_" + out.name)
    with src.open("rb") as f, tmp.open("wb") as g:
        reader = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start("ros2", "datagraph-bench")
        channels: dict[int, int] = {}
        image_channel = None
        for schema, channel, message in reader.iter_messages():
            if channel.id not in channels:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
                if channel.topic == TOPIC:
                    image_channel = channels[channel.id]
            if channel.topic == TOPIC:
                msg = ts.deserialize_cdr(message.data, "sensor_msgs/msg/CompressedImage")
                frames.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, bytes(msg.data)))
                frame_id = msg.header.frame_id  # kept: /tf_static chains the lidar to it (the extrinsic)
                continue
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        assert image_channel is not None, f"{src} has no camera"
        T = ts.types
        period = int(1e9 / RATE_HZ)
        stamp, end = frames[0][0], frames[-1][0]
        k = 0
        while stamp <= end:
            near = min(frames, key=lambda fr: abs(fr[0] - stamp))[1]
            img = Image.open(io.BytesIO(near)).convert("RGB").resize((640, 480), Image.Resampling.BILINEAR)
            img = ImageChops.offset(img, k % 5, 0)
            buf = io.BytesIO()
            img.save(buf, "JPEG", quality=85)
            hdr = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id=frame_id
            )
            msg = T["sensor_msgs/msg/CompressedImage"](
                header=hdr, format="jpeg", data=np.frombuffer(buf.getvalue(), dtype=np.uint8)
            )
            data = ts.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage")
            w.add_message(image_channel, stamp + 30_000_000, bytes(data), stamp + 30_000_000)
            stamp += period
            k += 1
        w.finish()
    tmp.replace(out)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--laps", type=int, nargs="+", default=[1, 3], help="the logs: 1 and 3 laps (RSS needs both)")
    args = ap.parse_args()
    logs = {laps: remux_10hz(cached_log("cam", rooms=6, seed=3, laps=laps, camera=True)) for laps in args.laps}
    res: dict[tuple[int, str], list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            for laps, log in logs.items():
                for mode in ("camera", "lidar") if r % 2 == 0 else ("lidar", "camera"):
                    out = str(Path(tmp) / f"{laps}_{mode}.datagraph")
                    cmd = [DATAGRAPH, "build", str(log), "-o", out, "--force", "-q", "--json"]
                    m = run_measured(cmd + (["--no-camera"] if mode == "lidar" else []))
                    m["json"] = json.loads(m["stdout"].strip().splitlines()[-1])
                    res.setdefault((laps, mode), []).append(m)
                    print(
                        f"round {r + 1}/{args.runs} {laps} lap(s) {mode}: {m['wall_s']:.1f} s, {m['rss_mib']:.0f} MiB",
                        file=sys.stderr,
                        flush=True,
                    )
    best = {k: min(v, key=lambda m: m["wall_s"]) for k, v in res.items()}
    cpu = {k: min(m["cpu_s"] for m in v) for k, v in res.items()}
    rss = {k: min(m["rss_mib"] for m in v) for k, v in res.items()}
    print(f"\nbench_camera: {machine()}\n")
    rows = []
    for laps in logs:
        cam, lid = best[(laps, "camera")], best[(laps, "lidar")]
        ratio = cam["wall_s"] / lid["wall_s"]
        rows.append(
            (
                f"{laps} lap(s): build with the camera / without ({cam['json']['nodes']} nodes, "
                f"{cam['json']['keyframes']} keyframes; camera pass {cam['json']['timings_s']['camera']:.1f} s)",
                f"{cam['wall_s']:.1f} / {lid['wall_s']:.1f} s = {ratio:.3f}x",
                f"<= {TARGET_TIME}x",
                ratio <= TARGET_TIME,
            )
        )
        rows.append(
            (
                f"{laps} lap(s): CPU time (user + system) with the camera / without (the figure under load)",
                f"{cpu[(laps, 'camera')]:.1f} / {cpu[(laps, 'lidar')]:.1f} s = "
                f"{cpu[(laps, 'camera')] / cpu[(laps, 'lidar')]:.3f}x",
                f"<= {TARGET_TIME}x",
                cpu[(laps, "camera")] / cpu[(laps, "lidar")] <= TARGET_TIME,
            )
        )
    for mode in ("camera", "lidar") if {1, 3} <= set(logs) else ():
        ratio = rss[(3, mode)] / rss[(1, mode)]
        rows.append(
            (
                f"peak RSS, 3 laps / 1 lap, {mode}",
                f"{rss[(3, mode)]:.0f} / {rss[(1, mode)]:.0f} MiB = {ratio:.2f}x",
                f"<= {TARGET_RSS}x",
                ratio <= TARGET_RSS,
            )
        )
    return 0 if table(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
