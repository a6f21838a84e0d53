"""Fuzz ``datagraph build`` with corrupted logs: no crash, no traceback, no hang, no leftover (issue 26).

    nice -n 10 .venv/bin/python bench/fuzz_inputs.py                      # the issue's counts
    .venv/bin/python bench/fuzz_inputs.py --flips 20 --lengths 5 --cuts 5 --bag-flips 10   # a quick pass
    .venv/bin/python bench/fuzz_inputs.py --only mcap-flip:17 --keep /tmp/case   # one case again, kept

Inputs, written once per run into a temporary folder with the real writers, from the same seed:

* ``sim.mcap``: ``datagraph simulate --rooms 6 --max-scans 12`` (the project's writer: one zstd chunk);
* ``raw.mcap``: the same records rewritten by mcap's own Writer with 64 KiB uncompressed chunks and no
  CRCs (0: none computed, as the spec allows), so a corruption reaches the message records instead of
  a chunk that a decompressor or CRC rejects whole;
* ``hall.bag``: 10 scans of the robustness corpus's hall, written by rosbags' ROS 1 Writer (uncompressed,
  a few chunks).

Kinds of case (each from its own ``random.Random(f"{seed}:{kind}:{index}")``, so a case is reproduced
alone by ``--only KIND:INDEX``):

* ``mcap-flip``: one byte of ``sim.mcap`` or ``raw.mcap`` set to another value; half the offsets anywhere
  in the file, half in its structure (record opcodes and lengths, headers, schemas, channels, indexes,
  footer, a message's CDR head up to its point data);
* ``mcap-length``: one length field (a record's, a chunk's sizes, a string's or array's prefix) set to
  0, off by a little, random, or past the end of any file (2^31, 2^62, all ones);
* ``mcap-cut``: the file cut at a random byte or next to a record boundary;
* ``bag-flip``: one byte of ``hall.bag`` changed, half anywhere, half in its structure.

Each case runs ``datagraph build CASE -o OUT/store.datagraph -q`` in a fresh process with its own empty
TMPDIR and a timeout, and passes when: the exit is 0 or 2 (1 is an uncaught exception, a negative one a
signal); neither stream holds a traceback; a failure prints exactly one ``error:`` line and nothing
else but warnings; the process ended within the timeout; and ``OUT`` and TMPDIR hold nothing afterwards
but, on exit 0, a complete store (graph.json that parses, every node's PLY present). A build that
succeeds on corrupted-but-readable data passes. Prints a table per kind and every failing case with
what reproduces it; exits 1 when any case failed.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH.parent / "tests"))
sys.path.insert(0, str(BENCH.parent / "tests" / "robustness"))

from logwriters import write_ros1_bag  # noqa: E402
from robust_helpers import BUILD_OPTS, PERIOD_S, STAMP0, TOPIC, clean_env, hall_scan  # noqa: E402

PY = sys.executable
MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
CDR_HEAD = 200  # a message's first bytes: its header, sizes, fields list, up to the point data
KINDS = ("mcap-flip", "mcap-length", "mcap-cut", "bag-flip")


# --- the inputs ---------------------------------------------------------------------------------


def make_inputs(folder: Path, seed: int) -> dict[str, Path]:
    """``sim.mcap``, ``raw.mcap`` and ``hall.bag`` in ``folder`` (see the module docstring)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    sim = folder / "sim.mcap"
    subprocess.run(
        [PY, "-m", "datagraph_cli", "simulate", str(sim), "--rooms", "6", "--max-scans", "12", "--seed", str(seed)],
        check=True,
        capture_output=True,
        env=clean_env(),
    )
    for extra in ("_gt.tum", "_scene.json"):
        sim.with_name(sim.stem + extra).unlink(missing_ok=True)
    raw = folder / "raw.mcap"
    with sim.open("rb") as src, raw.open("wb") as dst:
        reader = make_reader(src)
        header = reader.get_header()
        w = Writer(dst, chunk_size=64 * 1024, compression=CompressionType.NONE, enable_crcs=False)
        w.start(profile=header.profile, library="fuzz_inputs")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0), channel.metadata
                )
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        w.finish()
    scans = []
    for k in range(10):
        pts, times = hall_scan(k * 0.4, 0.0, 0.0, seed=seed * 1000 + k, columns=120)
        scans.append((STAMP0 + int(round(k * PERIOD_S * 1e9)), pts, times))
    bag = write_ros1_bag(folder / "hall.bag", TOPIC, scans, chunk_threshold=200_000)
    return {"sim.mcap": sim, "raw.mcap": raw, "hall.bag": bag}


# --- where the structure is ---------------------------------------------------------------------


@dataclass
class Layout:
    """A log's structural byte ranges and its length fields (offset, width in bytes)."""

    structure: list[tuple[int, int]] = field(default_factory=list)  # (start, end)
    lengths: list[tuple[int, int]] = field(default_factory=list)  # (offset, width)
    boundaries: list[int] = field(default_factory=list)  # record starts

    def structural_offset(self, rng: random.Random) -> int:
        total = sum(e - s for s, e in self.structure)
        k = rng.randrange(total)
        for s, e in self.structure:
            if k < e - s:
                return s + k
            k -= e - s
        raise AssertionError("unreachable")


def _mcap_records(data: bytes, start: int, end: int, out: Layout, top: bool) -> None:
    pos = start
    while pos + 9 <= end:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        body, stop = pos + 9, min(pos + 9 + length, end)
        out.boundaries.append(pos)
        out.lengths.append((pos + 1, 8))
        if opcode == 0x05:  # Message: channel id, sequence, two times; then the CDR head
            out.structure.append((pos, min(body + 22 + CDR_HEAD, stop)))
        elif opcode == 0x06 and stop - body >= 40:  # Chunk
            (clen,) = struct.unpack_from("<I", data, body + 28)
            out.lengths += [(body + 16, 8), (body + 28, 4), (body + 32 + clen, 8)]
            comp = data[body + 32 : body + 32 + clen]
            payload = body + 40 + clen
            out.structure.append((pos, payload))
            if comp == b"":
                _mcap_records(data, payload, stop, out, top=False)
        else:
            out.structure.append((pos, stop))
            if opcode in (0x03, 0x04) and stop - body >= 8:  # Schema, Channel: the first string prefix
                out.lengths.append((body + (2 if opcode == 0x03 else 4), 4))
            if opcode == 0x07 and stop - body >= 6:  # MessageIndex: its array's byte length
                out.lengths.append((body + 2, 4))
        if top and opcode == 0x02:  # Footer
            break
        pos += 9 + length


def mcap_layout(data: bytes) -> Layout:
    out = Layout(structure=[(0, 8), (len(data) - 8, len(data))])
    _mcap_records(data, 8, len(data) - 8, out, top=True)
    return out


def _bag_records(data: bytes, start: int, end: int, out: Layout) -> None:
    pos = start
    while pos + 4 <= end:
        (hlen,) = struct.unpack_from("<I", data, pos)
        if pos + 8 + hlen > end:
            break
        header = data[pos + 4 : pos + 4 + hlen]
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        body = pos + 8 + hlen
        out.boundaries.append(pos)
        out.lengths += [(pos, 4), (pos + 4 + hlen, 4)]
        op = header[header.find(b"op=") + 3 : header.find(b"op=") + 4] if b"op=" in header else b""
        if op == b"\x02":  # message data: the serialized PointCloud2's head
            out.structure.append((pos, min(body + CDR_HEAD, body + dlen)))
        elif op == b"\x05":  # chunk
            out.structure.append((pos, body))
            if b"compression=none" in header:
                _bag_records(data, body, body + dlen, out)
        else:
            out.structure.append((pos, body + dlen))
        pos = body + dlen


def bag_layout(data: bytes) -> Layout:
    out = Layout(structure=[(0, len(BAG_MAGIC))])
    _bag_records(data, len(BAG_MAGIC), len(data), out)
    return out


# --- the cases ----------------------------------------------------------------------------------


@dataclass
class Case:
    kind: str
    index: int
    source: str
    offset: int
    what: str  # "0x3a->0x7f", "len 8B 4096->0", "cut"
    data: bytes


def _flip(kind: str, index: int, source: str, data: bytes, layout: Layout, rng: random.Random) -> Case:
    off = rng.randrange(len(data)) if rng.random() < 0.5 else layout.structural_offset(rng)
    new = data[off] ^ rng.randrange(1, 256)
    out = bytearray(data)
    out[off] = new
    return Case(kind, index, source, off, f"0x{data[off]:02x}->0x{new:02x}", bytes(out))


def make_case(kind: str, index: int, seed: int, logs: dict[str, bytes], layouts: dict[str, Layout]) -> Case:
    rng = random.Random(f"{seed}:{kind}:{index}")
    if kind == "bag-flip":
        return _flip(kind, index, "hall.bag", logs["hall.bag"], layouts["hall.bag"], rng)
    source = rng.choice(["sim.mcap", "raw.mcap"])
    data, layout = logs[source], layouts[source]
    if kind == "mcap-flip":
        return _flip(kind, index, source, data, layout, rng)
    if kind == "mcap-length":
        off, width = rng.choice(layout.lengths)
        fmt = "<Q" if width == 8 else "<I"
        (old,) = struct.unpack_from(fmt, data, off)
        top = 2 ** (8 * width) - 1
        new = rng.choice(
            [
                0,
                max(old - rng.randint(1, 16), 0),
                old + rng.randint(1, 16),
                rng.randrange(len(data)),
                rng.randrange(top),
                min(2**31, top),
                min(2**62, top),
                top,
            ]
        )
        out = bytearray(data)
        struct.pack_into(fmt, out, off, new)
        return Case(kind, index, source, off, f"len {width}B {old}->{new}", bytes(out))
    if kind == "mcap-cut":
        if rng.random() < 0.5:
            cut = rng.randrange(1, len(data))
        else:
            cut = min(max(rng.choice(layout.boundaries) + rng.randint(-2, 9), 1), len(data) - 1)
        return Case(kind, index, source, cut, f"cut at {cut} of {len(data)}", data[:cut])
    raise ValueError(kind)


# --- one run ------------------------------------------------------------------------------------


@dataclass
class Outcome:
    case: Case
    exit: int | None  # None: killed at the timeout
    first_line: str
    problems: list[str]
    seconds: float


def _complete_store(store: Path) -> str | None:
    """None when ``store`` is a whole store, else what is wrong with it."""
    try:
        graph = json.loads((store / "graph.json").read_text())
    except (OSError, ValueError) as e:
        return f"graph.json unreadable ({type(e).__name__})"
    missing = [n.get("ply") for n in graph.get("nodes", []) if n.get("ply") and not (store / n["ply"]).is_file()]
    return f"missing {missing[:3]}" if missing else None


def run_case(case: Case, work: Path, timeout: float) -> Outcome:
    """Build ``case`` in a fresh folder under ``work`` and judge the outcome."""
    shutil.rmtree(work, ignore_errors=True)
    (work / "out").mkdir(parents=True)
    (work / "tmp").mkdir()
    log = work / f"case{Path(case.source).suffix}"
    log.write_bytes(case.data)
    store = work / "out" / "store.datagraph"
    opts = BUILD_OPTS if case.source.endswith(".bag") else ["-q"]
    cmd = [PY, "-m", "datagraph_cli", "build", str(log), "-o", str(store), *opts]
    env = clean_env({"TMPDIR": str(work / "tmp")})
    t0 = time.perf_counter()
    problems: list[str] = []
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=work)
        code: int | None = proc.returncode
        stdout, stderr = proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as e:
        code = None
        stdout = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        stderr = (e.stderr or b"").decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        problems.append(f"hang: no exit in {timeout:.0f} s")
    seconds = time.perf_counter() - t0
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    first = next((ln for ln in lines if not ln.startswith("warning:")), lines[0] if lines else "")
    if code is not None and code not in (0, 2):
        problems.append(f"exit {code}")
    if "Traceback" in stderr or "Traceback" in stdout:
        problems.append("traceback")
    if code == 2:
        errors = [ln for ln in lines if ln.startswith("error:")]
        others = [ln for ln in lines if not ln.startswith(("error:", "warning:"))]
        if len(errors) != 1 or others:
            problems.append(f"{len(errors)} error line(s), {len(others)} other line(s)")
    left = sorted(p.name for p in (work / "out").iterdir() if not (code == 0 and p == store))
    left += sorted("TMPDIR/" + p.name for p in (work / "tmp").iterdir())
    if left:
        problems.append(f"left behind: {left[:4]}")
    if code == 0:
        bad = _complete_store(store)
        if bad:
            problems.append(f"store incomplete: {bad}")
    return Outcome(case, code, first.replace(f"{work}/", "")[:200], problems, seconds)


# --- the run ------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flips", type=int, default=300, help="single-byte flips of an MCAP")
    ap.add_argument("--lengths", type=int, default=30, help="corrupted record lengths of an MCAP")
    ap.add_argument("--cuts", type=int, default=30, help="truncations of an MCAP")
    ap.add_argument("--bag-flips", type=int, default=100, help="single-byte flips of a ROS 1 bag")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds before a build counts as hung")
    ap.add_argument("--only", action="append", default=[], help="KIND:INDEX, run only these cases")
    ap.add_argument("--keep", type=Path, help="write each case's input here (with --only: to reproduce)")
    args = ap.parse_args(argv)

    counts = {"mcap-flip": args.flips, "mcap-length": args.lengths, "mcap-cut": args.cuts, "bag-flip": args.bag_flips}
    if args.only:
        wanted = [(k, int(i)) for k, _, i in (s.rpartition(":") for s in args.only)]
    else:
        wanted = [(k, i) for k in KINDS for i in range(counts[k])]
    with tempfile.TemporaryDirectory(prefix="dg-fuzz-") as tmp:
        root = Path(tmp)
        paths = make_inputs(root, args.seed)
        logs = {name: p.read_bytes() for name, p in paths.items()}
        layouts = {n: (bag_layout(d) if n.endswith(".bag") else mcap_layout(d)) for n, d in logs.items()}
        for name, data in logs.items():
            base = run_case(Case("intact", 0, name, 0, "none", data), root / "work", args.timeout)
            if base.exit != 0 or base.problems:
                print(f"the intact {name} does not build cleanly: {base.problems} {base.first_line}")
                return 1
            print(f"{name}: {len(data)} bytes, builds in {base.seconds:.1f} s", file=sys.stderr)
        outcomes: list[Outcome] = []
        t0 = time.perf_counter()
        for n, (kind, index) in enumerate(wanted, 1):
            case = make_case(kind, index, args.seed, logs, layouts)
            if args.keep:
                args.keep.mkdir(parents=True, exist_ok=True)
                (args.keep / f"{kind}-{index}{Path(case.source).suffix}").write_bytes(case.data)
            res = run_case(case, root / "work", args.timeout)
            outcomes.append(res)
            if res.problems:
                print(f"FAIL {describe(res)}", file=sys.stderr, flush=True)
            if n % 25 == 0:
                print(f"  {n}/{len(wanted)} cases, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return report(outcomes)


def describe(res: Outcome) -> str:
    c = res.case
    return (
        f"{c.kind}:{c.index} {c.source} offset {c.offset} {c.what}: exit {res.exit}, "
        f"{'; '.join(res.problems)} | {res.first_line}"
    )


def report(outcomes: list[Outcome]) -> int:
    print(f"{'kind':<12} {'cases':>5} {'exit 0':>6} {'exit 2':>6} {'failed':>6} {'max s':>6}")
    for kind in KINDS:
        rows = [o for o in outcomes if o.case.kind == kind]
        if not rows:
            continue
        ex = Counter(o.exit for o in rows)
        failed = sum(1 for o in rows if o.problems)
        slowest = max(o.seconds for o in rows)
        print(f"{kind:<12} {len(rows):>5} {ex[0]:>6} {ex[2]:>6} {failed:>6} {slowest:>6.1f}")
    errors = Counter(o.first_line.split(":")[1].strip()[:60] for o in outcomes if o.exit == 2 and ":" in o.first_line)
    if errors:
        print("\nmost frequent errors (exit 2):")
        for text, n in errors.most_common(8):
            print(f"  {n:>4}  {text}")
    failing = [o for o in outcomes if o.problems]
    if failing:
        print(f"\n{len(failing)} failing case(s) (reproduce one: --only KIND:INDEX --keep DIR):")
        for o in failing:
            print(f"  {describe(o)}")
        return 1
    print(f"\nall {len(outcomes)} cases passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
