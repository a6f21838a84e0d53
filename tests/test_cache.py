"""AnswerCache: keys, hit/miss, persistence, clear, threads, corrupt files, secrets."""

from __future__ import annotations

import json
import sqlite3
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from datagraph_cli.ask.cache import AnswerCache, cache_key, normalise_question
from datagraph_cli.errors import StoreError
from datagraph_cli.types import Answer, Detection

BASE = ("a" * 64, "Is there a door?", "openai", "qwen2.5vl:7b", "openai-1")


def ans(text="a door on the left wall", found=True, **details) -> Answer:
    return Answer(answer=text, found=found, backend="openai", model="qwen2.5vl:7b", details=details)


@pytest.fixture
def cache(tmp_path):
    with AnswerCache(tmp_path / "cache" / "answers.sqlite") as c:
        yield c


def test_miss_then_hit(cache):
    k = cache.key(*BASE)
    assert cache.get(k) is None
    cache.put(k, ans(payload_bytes=1234, usage={"total_tokens": 700}))
    got = cache.get(k)
    assert (got.answer, got.found, got.backend, got.model) == (
        "a door on the left wall",
        True,
        "openai",
        "qwen2.5vl:7b",
    )
    assert got.details["payload_bytes"] == 1234 and got.details["usage"] == {"total_tokens": 700}
    assert got.details["cached"] is True
    for found in (False, None):
        cache.put(k, ans(found=found))  # replace
        assert cache.get(k).found is found
    assert len(cache) == 1


def test_key_is_sensitive_to_every_component():
    base = cache_key(*BASE)
    assert len(base) == 64 and int(base, 16) >= 0
    for i, other in enumerate(["b" * 64, "Is there a window?", "builtin", "llava:13b", "openai-2"]):
        changed = list(BASE)
        changed[i] = other
        assert cache_key(*changed) != base, f"component {i} ignored"
    # case of the question matters; whitespace does not
    assert cache_key(BASE[0], "is there a door?", *BASE[2:]) != base
    assert cache_key(BASE[0], "  Is there\n\ta   door? ", *BASE[2:]) == base
    # no separator ambiguity
    assert cache_key("h", "a", "b|c", "m", "v") != cache_key("h", "a|b", "c", "m", "v")


def test_normalise_question():
    assert normalise_question("  is there\n a   door?\t") == "is there a door?"


def test_empty_content_hash_is_refused():
    with pytest.raises(ValueError, match="content_hash"):
        cache_key("", *BASE[1:])


def test_persists_across_instances(tmp_path):
    path = tmp_path / "answers.sqlite"
    k = cache_key(*BASE)
    with AnswerCache(path) as c:
        c.put(k, ans())
    with AnswerCache(path) as c:
        assert c.get(k).answer == "a door on the left wall"
        assert c.stats()["entries"] == 1


def test_clear_counts_and_empties(cache):
    keys = [cache.key(f"{i:064x}", *BASE[1:]) for i in range(5)]
    for k in keys:
        cache.put(k, ans())
    assert cache.clear() == 5
    assert all(cache.get(k) is None for k in keys)
    assert cache.clear() == 0


def test_stats(cache):
    cache.put(cache.key(*BASE), ans())
    cache.put(cache.key("c" * 64, *BASE[1:]), ans())
    cache.put("x", Answer("no", False, "builtin", "geometric-analyst-1"))
    s = cache.stats()
    assert s["entries"] == 3
    assert s["by_backend"] == {"openai/qwen2.5vl:7b": 2, "builtin/geometric-analyst-1": 1}
    assert s["bytes"] > 0 and s["oldest"] <= s["newest"]
    assert s["path"].endswith("answers.sqlite")


def test_secrets_and_numpy_in_details(cache, tmp_path):
    secret = "sk-test-CACHE-SECRET-4d2e"
    k = cache.key(*BASE)
    cache.put(
        k,
        ans(
            api_key=secret,
            headers={"Authorization": f"Bearer {secret}"},
            nested={"Authorization": secret, "ok": np.float32(0.5), "arr": np.arange(3)},
            estimated_input_tokens=np.int64(765),
        ),
    )
    got = cache.get(k).details
    assert "api_key" not in got and "headers" not in got and "Authorization" not in got["nested"]
    assert got["nested"]["ok"] == 0.5 and got["nested"]["arr"] == [0, 1, 2]
    assert got["estimated_input_tokens"] == 765
    cache.close()
    for f in (tmp_path / "cache").iterdir():  # main file and WAL
        assert secret.encode() not in f.read_bytes()


def test_threads_share_one_cache(cache):
    def work(i: int) -> bool:
        k = cache.key(f"{i % 20:064x}", f"question {i % 7}", "openai", "m", "v")
        cache.put(k, ans(text=f"answer {i % 20}/{i % 7}"))
        got = cache.get(k)
        return got is not None and got.answer == f"answer {i % 20}/{i % 7}"

    barrier = threading.Barrier(8)

    def start(i):
        if i < 8:
            barrier.wait(timeout=10)
        return work(i)

    with ThreadPoolExecutor(8) as pool:
        assert all(pool.map(start, range(400)))
    assert len(cache) == 140  # i -> (i % 20, i % 7) covers all 20 x 7 pairs (CRT)
    assert cache.stats()["entries"] == len({(i % 20, i % 7) for i in range(400)})


def test_two_instances_same_file(tmp_path):
    path = tmp_path / "answers.sqlite"
    with AnswerCache(path) as a, AnswerCache(path) as b:
        k = cache_key(*BASE)
        a.put(k, ans())
        assert b.get(k).answer == "a door on the left wall"


def test_corrupt_file_is_moved_aside_and_rebuilt(tmp_path, caplog):
    path = tmp_path / "answers.sqlite"
    path.write_bytes(b"this is not sqlite at all\n" * 200)
    with AnswerCache(path) as c:
        assert c.get(cache_key(*BASE)) is None
        c.put(cache_key(*BASE), ans())
        assert len(c) == 1
    aside = list(tmp_path.glob("answers.sqlite.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes().startswith(b"this is not sqlite")
    assert "moved it to" in caplog.text


def test_damaged_pages_are_detected(tmp_path):
    path = tmp_path / "answers.sqlite"
    with AnswerCache(path) as c:
        for i in range(300):
            c.put(cache_key(f"{i:064x}", *BASE[1:]), ans(text="x" * 200))
    con = sqlite3.connect(path)
    con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    con.close()
    raw = bytearray(path.read_bytes())
    page = 4096
    assert len(raw) > 6 * page
    raw[3 * page : 5 * page] = b"\xff" * (2 * page)  # trash two interior pages, keep the header
    path.write_bytes(bytes(raw))
    with AnswerCache(path) as c:  # rebuilt rather than failing later mid-query
        assert len(c) == 0
    assert list(tmp_path.glob("answers.sqlite.corrupt-*"))


def test_unreadable_entry_is_a_miss_and_is_dropped(tmp_path, caplog):
    path = tmp_path / "answers.sqlite"
    k, other = cache_key(*BASE), cache_key("b" * 64, *BASE[1:])
    with AnswerCache(path) as c:
        c.put(k, ans())
        c.put(other, ans(text="a window"))
    with sqlite3.connect(path) as con:  # another program damages one row
        con.execute("UPDATE answers SET answer_json = ? WHERE key = ?", ('{"answer": 1', k))
    with AnswerCache(path) as c:
        assert c.get(k) is None
        assert "dropping an unreadable entry" in caplog.text
        assert len(c) == 1 and c.get(other).answer == "a window"  # the others are kept


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "answers.sqlite"
    con = sqlite3.connect(path)
    con.execute("PRAGMA user_version=99")
    con.close()
    with pytest.raises(StoreError, match="newer datagraph.*upgrade"):
        AnswerCache(path)
    assert path.exists()  # not clobbered


def test_directory_path_is_refused(tmp_path):
    with pytest.raises(StoreError, match="is a directory"):
        AnswerCache(tmp_path)


def test_closed_cache_raises_store_error(tmp_path):
    c = AnswerCache(tmp_path / "a.sqlite")
    c.close()
    with pytest.raises(StoreError, match="closed"):
        c.get("k")


def test_answer_json_is_plain(tmp_path):
    path = tmp_path / "answers.sqlite"
    k = cache_key(*BASE)
    with AnswerCache(path) as c:
        c.put(k, ans(latency_s=1.5))
        c.put(k, c.get(k))  # an answer read back (details["cached"] set) and stored again
    with sqlite3.connect(path) as con:
        blob, backend, model = con.execute(
            "SELECT answer_json, backend, model FROM answers WHERE key = ?", (k,)
        ).fetchone()
    data = json.loads(blob)
    assert data == {
        "answer": "a door on the left wall",
        "found": True,
        "backend": "openai",
        "model": "qwen2.5vl:7b",
        "details": {"latency_s": 1.5},
        "detections": [],
    }
    assert (backend, model) == ("openai", "qwen2.5vl:7b")


def test_detections_come_back_from_the_cache_and_a_bad_one_drops_the_entry(tmp_path):
    path = tmp_path / "answers.sqlite"
    k = cache_key(*BASE)
    seen = Detection("gas cylinder", [4.87, 5.62, 0.19], [0.33, 0.23, 1.48], 0.9, "object 0")
    with AnswerCache(path) as c:
        c.put(k, Answer("two", True, "openai", "m", {}, [seen, Detection("person", [1.0, 2.0, 0.1])]))
        back = c.get(k)
        assert back is not None and back.detections == [seen, Detection("person", [1.0, 2.0, 0.1])]
    with sqlite3.connect(path) as con:  # an entry written by hand with a detection that has no position
        blob = json.loads(con.execute("SELECT answer_json FROM answers").fetchone()[0])
        blob["detections"][0]["position"] = [1.0, "x", 2.0]
        con.execute("UPDATE answers SET answer_json = ?", (json.dumps(blob),))
    with AnswerCache(path) as c:
        assert c.get(k) is None and len(c) == 0


def test_payloads_are_kept_beside_the_answers_and_cleared_with_them(tmp_path):
    path = tmp_path / "answers.sqlite"
    with AnswerCache(path) as c:
        assert c.get_payload("p") is None
        c.put_payload("p", b"\x00payload bytes\xff")
        c.put(cache_key(*BASE), ans())
    with AnswerCache(path) as c:
        assert c.get_payload("p") == b"\x00payload bytes\xff"
        assert len(c) == 1  # payloads are not answers
        assert c.clear() == 1
        assert c.get_payload("p") is None


def test_backend_answers_round_trip_without_the_key(tmp_path):
    """An OpenAIBackend answer (real HTTP, see test_lmm_openai) stored and read back, key-free."""
    from fake_lmm import FAKE_KEY, FakeLMM
    from test_lmm_openai import backend, snapshot

    with FakeLMM() as srv, backend(srv, api_key=FAKE_KEY) as b, AnswerCache(tmp_path / "a.sqlite") as c:
        snap = snapshot()
        k = c.key(snap.content_hash, "Is there a table?", b.name, b.model, b.prompt_version)
        first = b.answer(snap, "Is there a table?")
        c.put(k, first)
        again = c.get(k)
        assert (again.answer, again.found) == (first.answer, first.found)
        assert again.details["payload_bytes"] == first.details["payload_bytes"]
        assert srv.requests[0].auth == f"Bearer {FAKE_KEY}"
    for f in tmp_path.iterdir():
        assert FAKE_KEY.encode() not in f.read_bytes()
