"""One benchmark run in a fresh process: ``_child.py MODE LOG OUT``; prints one JSON line.

MODE ``bare``: the baseline, only decode the scans and call ``KissICP.register_frame``.
MODE ``build-threads`` / ``build-serial``: ``build_datagraph`` with / without the helper threads;
``-nolc`` after either: without loop closure.
"""

from __future__ import annotations

import json
import sys
import time


def bare(log: str) -> dict:
    from kiss_icp.kiss_icp import KissICP

    from datagraph_cli.build.odometry import OdometryConfig
    from datagraph_cli.io.logs import open_log

    # The baseline reads in line (LogReader.read_ahead stays off): file reads and chunk decompression on
    # the loop's own thread, as a plain decode-and-register loop does. (The build reads ahead on a
    # thread when its scans are dense: pipeline.build_datagraph.)

    t0 = time.perf_counter()
    kiss = KissICP(config=OdometryConfig().kiss_config())
    decode = register = 0.0
    n = 0
    with open_log(log) as reader:
        scans = reader.scans(reader.select_topic(None))
        while True:
            t1 = time.perf_counter()
            scan = next(scans, None)
            t2 = time.perf_counter()
            decode += t2 - t1
            if scan is None:
                break
            kiss.register_frame(scan.points, scan.times)
            register += time.perf_counter() - t2
            n += 1
    return {"work_s": time.perf_counter() - t0, "scans": n, "timings": {"decode": decode, "register": register}}


def build(log: str, out: str, overlap: bool, loop_closure: bool = True) -> dict:
    from datagraph_cli.build.pipeline import BuildConfig, build_datagraph

    t0 = time.perf_counter()
    config = BuildConfig(overlap=overlap)
    config.loop_closure.enabled = loop_closure
    res = build_datagraph(log, out, config, force=True)
    return {
        "work_s": time.perf_counter() - t0,
        "scans": res.scans_registered,
        "nodes": res.nodes,
        "timings": res.timings,
    }


if __name__ == "__main__":
    mode, log, out = sys.argv[1:4]
    result = (
        bare(log)
        if mode == "bare"
        else build(log, out, overlap=mode.startswith("build-threads"), loop_closure=not mode.endswith("-nolc"))
    )
    result["cpu_s"] = time.process_time()
    print(json.dumps(result))
