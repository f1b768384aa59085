"""The VLM labeller (train/vlm_labeler.py) against a real chat-completions server on 127.0.0.1.

No real VLM is ever called: train/vlm_benchmark.py's LocalChatServer answers with scripted replies
and injected faults.
"""

import argparse
import email.utils
import json
import logging
import pathlib
import sys
import threading
import time

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "train"))

import labelers  # noqa: E402
import vlm_labeler  # noqa: E402
from labelers import LabelingStopped  # noqa: E402
from vlm_labeler import VLMLabeler, parse_label, parse_retry_after  # noqa: E402
from vlm_benchmark import LocalChatServer, Reply, chat_body, request_images, request_text  # noqa: E402

GOAL = "open the drawer"
SECRET = "sk-or-v1-THIS-IS-A-TEST-SECRET-4242"


def pairs(n, seed=0):
    """n random image pairs; pixel [0,0,0] of image 1 holds the pair index (to check order)."""
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)
    a[:, 0, 0, 0] = np.arange(n)
    return a, b


def label(lab, a, b):
    n = len(a)
    return lab.label(a, b, np.zeros(n), np.zeros(n), np.zeros(n, bool), np.zeros(n, bool))


def make(server, tmp_path=None, **kw):
    kw.setdefault("api_key_env", "TEST_VLM_KEY")
    kw.setdefault("backoff", 0.01)
    kw.setdefault("timeout", 5.0)
    kw.setdefault("concurrency", 4)
    kw.setdefault("seed", 0)
    cache = kw.pop("cache_dir", None if tmp_path is None else tmp_path / "label_cache")
    return VLMLabeler(GOAL, base_url=server.base_url, cache_dir=cache, **kw)


def by_index_responder(fn):
    """Answer each single-request comparison with fn(pair_index) as the reply content."""
    def respond(body, index, headers):
        imgs = request_images(body)
        if not imgs:  # the text-only label call of the two-stage prompt
            return Reply(body=chat_body("1"))
        return Reply(body=chat_body(fn(int(imgs[0][0, 0, 0])), cost=0.001))
    return respond


# ---------------------------------------------------------------------------------------------
# parsing
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text,expected", [
    ("Image 1: a.\nImage 2: b.\nLABEL: 1", 1),
    ("blah\nlabel:0", 0),
    ("blah\n  **Label**: -1  ", -1),
    ("blah\nLABEL = 1.", 1),
    ("1", 1),
    ("-1", -1),
    (" `0` ", 0),
    ("The second image is better.\n1", 1),
    ("LABEL: 1\nLABEL: 0", None),           # contradictory
    ("LABEL: 2", None),
    ("LABEL: 0.5", None),
    ("I think image 1 is better", None),     # never guessed
    ("10", None),
    ("", None),
    (None, None),
])
def test_parse_label(text, expected):
    assert parse_label(text) == expected


def test_parse_retry_after():
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after("0.5") == 0.5
    assert parse_retry_after(None) is None
    assert parse_retry_after("soon") is None
    future = email.utils.formatdate(time.time() + 30, usegmt=True)
    assert 27 <= parse_retry_after(future) <= 31
    past = email.utils.formatdate(time.time() - 30, usegmt=True)
    assert parse_retry_after(past) == 0.0


# ---------------------------------------------------------------------------------------------
# request format
# ---------------------------------------------------------------------------------------------


def test_single_request_one_call_per_pair_with_both_pngs(tmp_path, monkeypatch):
    monkeypatch.setenv("TEST_VLM_KEY", SECRET)
    a, b = pairs(6)
    with LocalChatServer(by_index_responder(lambda i: f"Image 1: x\nImage 2: y\nLABEL: {[0, 1, -1][i % 3]}")) as srv:
        with make(srv, tmp_path, model="google/gemma-3-12b-it") as lab:
            out = label(lab, a, b)
            s = lab.stats()
    assert out.dtype == np.int8
    assert out.tolist() == [0, 1, -1, 0, 1, -1]  # pair order kept
    assert len(srv.requests) == 6 and s["requests"] == 6 == lab.calls
    seen = set()
    for req in srv.requests:
        body = req["body"]
        assert req["path"] == "/v1/chat/completions"
        assert req["headers"]["Authorization"] == f"Bearer {SECRET}"
        assert body["model"] == "google/gemma-3-12b-it"
        content = body["messages"][0]["content"]
        assert [p["type"] for p in content] == ["text", "image_url", "image_url"]  # text first
        assert GOAL in content[0]["text"] and "LABEL" in content[0]["text"]
        imgs = request_images(body)
        i = int(imgs[0][0, 0, 0])
        assert np.array_equal(imgs[0], a[i]) and np.array_equal(imgs[1], b[i])  # valid, lossless PNGs
        seen.add(i)
    assert seen == set(range(6))
    assert s["labels"] == {"0": 2, "1": 2, "-1": 2}
    assert s["prompt_tokens"] == 600 and s["completion_tokens"] == 60
    assert s["cost_usd"] == pytest.approx(0.006)
    assert s["latency_p50_s"] is not None and s["latency_p95_s"] >= s["latency_p50_s"]


def test_two_stage_two_calls_per_pair(tmp_path):
    a, b = pairs(3)

    def respond(body, index, headers):
        imgs = request_images(body)
        if imgs:
            i = int(imgs[0][0, 0, 0])
            return Reply(body=chat_body(f"ANALYSIS-{i}: image {2 - i % 2} is further along"))
        text = request_text(body)
        i = int(text.split("ANALYSIS-")[1].split(":")[0])
        return Reply(body=chat_body(str(i % 2)))

    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, prompt="two", max_tokens=1024, label_tokens=16) as lab:
            out = label(lab, a, b)
    assert out.tolist() == [0, 1, 0]
    assert len(srv.requests) == 6 and lab.calls == 6
    assert lab.vlm_calls == 6 and lab.stats()["vlm_calls"] == 6   # a VLM's API calls are its own requests
    first = [r["body"] for r in srv.requests if request_images(r["body"])]
    second = [r["body"] for r in srv.requests if not request_images(r["body"])]
    assert len(first) == 3 and len(second) == 3
    for body in first:
        assert len(request_images(body)) == 2 and body["max_tokens"] == 1024
        assert GOAL in request_text(body)
    for body in second:
        assert isinstance(body["messages"][0]["content"], str) and body["max_tokens"] == 16
        assert "ANALYSIS-" in request_text(body) and GOAL in request_text(body)


def test_no_key_for_openrouter_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("SURELY_UNSET_KEY", raising=False)
    with pytest.raises(ValueError, match="SURELY_UNSET_KEY"):
        VLMLabeler(GOAL, api_key_env="SURELY_UNSET_KEY")


def test_attribution_headers(tmp_path):
    with LocalChatServer() as srv:
        with make(srv, tmp_path, app_url="https://example.org/rapid", app_name="rapid-test") as lab:
            label(lab, *pairs(1))
    h = srv.requests[0]["headers"]
    assert h["HTTP-Referer"] == "https://example.org/rapid" and h["X-Title"] == "rapid-test"
    assert "Authorization" not in h  # a local server without a key gets none


# ---------------------------------------------------------------------------------------------
# faults
# ---------------------------------------------------------------------------------------------


def test_429_retry_after_is_honoured(tmp_path):
    def respond(body, index, headers):
        if index == 0:
            return Reply(429, {"error": {"code": 429, "message": "rate limited"}}, {"Retry-After": "0.6"})
        return Reply(body=chat_body("LABEL: 0"))

    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, concurrency=1) as lab:
            out = label(lab, *pairs(1))
            s = lab.stats()
    assert out.tolist() == [0]
    assert len(srv.requests) == 2 and s["requests"] == 2 and s["retries"] == 1
    gap = srv.requests[1]["time"] - srv.requests[0]["time"]
    assert gap >= 0.6


def test_500_then_success(tmp_path):
    def respond(body, index, headers):
        return Reply(500, "internal error") if index == 0 else Reply(body=chat_body("LABEL: 1"))

    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, concurrency=1) as lab:
            assert label(lab, *pairs(1)).tolist() == [1]
            assert lab.calls == 2 and lab.stats()["failed"] == 0


def test_timeout_is_retried_then_gives_up(tmp_path):
    def respond(body, index, headers):
        return Reply(body=chat_body("LABEL: 1"), delay=1.0 if index == 0 else 0.0)

    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, concurrency=1, timeout=0.3) as lab:
            assert label(lab, *pairs(1)).tolist() == [1]
            assert lab.calls == 2

    with LocalChatServer(lambda body, i, h: Reply(body=chat_body("LABEL: 1"), delay=1.0)) as srv:
        with make(srv, tmp_path / "x", concurrency=1, timeout=0.2, retries=1) as lab:
            assert label(lab, *pairs(1)).tolist() == [-1]  # no label, not a preference
            s = lab.stats()
    assert s["failed"] == 1 and s["requests"] == 2 and s["labels"]["-1"] == 1


def test_malformed_content_is_unparseable_and_not_retried(tmp_path):
    with LocalChatServer(lambda body, i, h: Reply(body=chat_body("The first image looks better to me."))) as srv:
        with make(srv, tmp_path) as lab:
            assert label(lab, *pairs(2)).tolist() == [-1, -1]
            s = lab.stats()
    assert s["unparseable"] == 2 and s["requests"] == 2 and s["failed"] == 0


@pytest.mark.parametrize("bad", [
    {"error": {"code": 502, "message": "provider returned error"}},
    {"id": "x", "choices": [{"finish_reason": "error", "message": {"role": "assistant", "content": "LABEL: 1"}}]},
    {"id": "x", "choices": []},
    chat_body(""),
    "not json at all",
])
def test_error_inside_http_200_gives_no_label(tmp_path, bad):
    with LocalChatServer(lambda body, i, h: Reply(200, bad)) as srv:
        with make(srv, tmp_path, retries=1) as lab:
            assert label(lab, *pairs(1)).tolist() == [-1]
            s = lab.stats()
    assert s["failed"] == 1 and s["unparseable"] == 0 and s["requests"] == 2
    assert s["labels"] == {"0": 0, "1": 0, "-1": 1}
    # a failure is not cached: the next run asks again
    assert not (tmp_path / "label_cache" / "labels.jsonl").read_text().strip()


def test_400_is_not_retried_but_the_run_goes_on(tmp_path):
    def respond(body, index, headers):
        imgs = request_images(body)
        if int(imgs[0][0, 0, 0]) == 0:
            return Reply(400, {"error": {"code": 400, "message": "image too large"}})
        return Reply(body=chat_body("LABEL: 0"))

    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path) as lab:
            assert label(lab, *pairs(3)).tolist() == [-1, 0, 0]
            assert lab.calls == 3 and lab.stats()["failed"] == 1


def test_401_fails_fast(tmp_path):
    with LocalChatServer(lambda body, i, h: Reply(401, {"error": {"code": 401, "message": "bad key"}})) as srv:
        with make(srv, tmp_path, concurrency=1, retries=5, backoff=1.0) as lab:
            t0 = time.perf_counter()
            with pytest.raises(LabelingStopped, match="credentials") as exc:
                label(lab, *pairs(5))
            assert time.perf_counter() - t0 < 1.0
    assert len(srv.requests) == 1  # no retry, no further pair
    assert exc.value.labels.tolist() == [-1] * 5 and not exc.value.done.any()


def test_402_stops_with_labels_persisted(tmp_path):
    def respond(body, index, headers):
        if index >= 3:
            return Reply(402, {"error": {"code": 402, "message": "Insufficient credits"}})
        return Reply(body=chat_body(f"LABEL: {index % 2}", cost=0.01))

    a, b = pairs(6)
    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, concurrency=1) as lab:
            with pytest.raises(LabelingStopped, match="402") as exc:
                label(lab, a, b)
            # stays stopped: no further request
            with pytest.raises(LabelingStopped):
                label(lab, a[3:], b[3:])
        assert len(srv.requests) == 4
    e = exc.value
    assert e.labels.tolist() == [0, 1, 0, -1, -1, -1]
    assert e.done.tolist() == [True, True, True, False, False, False]
    lines = (tmp_path / "label_cache" / "labels.jsonl").read_text().splitlines()
    assert len(lines) == 3
    # a resumed run with the same cache pays nothing for the three, and asks only for the rest
    with LocalChatServer(lambda body, i, h: Reply(body=chat_body("LABEL: 1"))) as srv2:
        with make(srv2, tmp_path, concurrency=1) as lab2:
            assert label(lab2, a, b).tolist() == [0, 1, 0, 1, 1, 1]
            assert lab2.calls == 3 and lab2.stats()["cache_hits"] == 3


def test_402_inside_a_200_body_also_stops(tmp_path):
    with LocalChatServer(lambda body, i, h: Reply(200, {"error": {"code": 402, "message": "no credits"}})) as srv:
        with make(srv, tmp_path, concurrency=1) as lab:
            with pytest.raises(LabelingStopped, match="402"):
                label(lab, *pairs(2))
    assert len(srv.requests) == 1


def test_call_cap_and_cost_cap(tmp_path):
    ok = lambda body, i, h: Reply(body=chat_body("LABEL: 0", cost=0.01))  # noqa: E731
    with LocalChatServer(ok) as srv:
        with make(srv, tmp_path / "a", concurrency=1, max_calls=2) as lab:
            with pytest.raises(LabelingStopped, match="call cap") as exc:
                label(lab, *pairs(4))
    assert len(srv.requests) == 2 and exc.value.done.tolist() == [True, True, False, False]

    with LocalChatServer(ok) as srv:
        with make(srv, tmp_path / "b", concurrency=1, max_cost=0.025) as lab:
            with pytest.raises(LabelingStopped, match="cost cap") as exc:
                label(lab, *pairs(5))
            assert lab.stats()["cost_usd"] == pytest.approx(0.03)
    assert len(srv.requests) == 3 and exc.value.done.sum() == 3


def test_price_flags_estimate_cost_when_server_reports_none(tmp_path):
    with LocalChatServer(lambda body, i, h: Reply(body=chat_body("LABEL: 0", prompt_tokens=1000, completion_tokens=100))) as srv:
        with make(srv, tmp_path, price_prompt=0.1, price_completion=0.2) as lab:
            label(lab, *pairs(2))
            assert lab.stats()["cost_usd"] == pytest.approx(2 * (1000 * 0.1 + 100 * 0.2) / 1e6)


def test_circuit_breaker(tmp_path):
    with LocalChatServer(lambda body, i, h: Reply(503, "down")) as srv:
        with make(srv, tmp_path, concurrency=1, retries=1, breaker=3) as lab:
            with pytest.raises(LabelingStopped, match="circuit breaker") as exc:
                label(lab, *pairs(10))
            s = lab.stats()
    assert s["failed"] == 3 and len(srv.requests) == 6 and not exc.value.done.any()


def test_connection_refused_is_a_failure(tmp_path):
    srv = LocalChatServer()
    url = srv.base_url
    srv._httpd.server_close()  # nothing listens there any more
    lab = VLMLabeler(GOAL, base_url=url, api_key_env="TEST_VLM_KEY", retries=1, backoff=0.01, cache_dir=None)
    try:
        assert label(lab, *pairs(1)).tolist() == [-1]
        assert lab.stats()["failed"] == 1 and lab.calls == 2
    finally:
        lab.close()


def test_wrong_base_url_404_stops_with_a_hint(tmp_path):
    with LocalChatServer() as srv:
        lab = VLMLabeler(GOAL, base_url=srv.base_url[:-3], api_key_env="TEST_VLM_KEY", cache_dir=None)  # no /v1
        srv.responder = lambda body, i, h: Reply(404, {"error": {"message": "no such route"}})
        with pytest.raises(LabelingStopped, match="vlm-base-url"):
            label(lab, *pairs(1))
        lab.close()


# ---------------------------------------------------------------------------------------------
# concurrency, cache, secrets
# ---------------------------------------------------------------------------------------------


def test_requests_really_overlap(tmp_path):
    def respond(body, index, headers):
        i = int(request_images(body)[0][0, 0, 0])
        return Reply(body=chat_body(f"LABEL: {i % 2}"), delay=0.5)

    a, b = pairs(16)
    with LocalChatServer(respond) as srv:
        with make(srv, tmp_path, concurrency=16) as lab:
            t0 = time.perf_counter()
            out = label(lab, a, b)
            dt = time.perf_counter() - t0
    assert out.tolist() == [i % 2 for i in range(16)]
    assert srv.max_in_flight >= 8  # (not all 16: a loaded 2-core machine staggers the starts)
    assert dt < 16 * 0.5 / 3  # far below the serial time of 8 s


def test_cache_avoids_a_second_request(tmp_path):
    a, b = pairs(4)
    with LocalChatServer(by_index_responder(lambda i: f"LABEL: {i % 2}")) as srv:
        with make(srv, tmp_path) as lab:
            first = label(lab, a, b)
            assert lab.calls == 4
            again = label(lab, a, b)
            assert lab.calls == 4 and np.array_equal(first, again)
            assert lab.stats()["cache_hits"] == 4
            # duplicates inside one batch are asked once
            label(lab, np.stack([a[0], a[0]]) * 0 + 7, np.stack([b[0], b[0]]))
            assert lab.calls == 5
        # a fresh labeller on the same directory (a resumed run) pays nothing
        with make(srv, tmp_path) as lab:
            assert label(lab, a, b).tolist() == first.tolist() and lab.calls == 0
        # the key covers the model, the prompt format and the order of the images
        with make(srv, tmp_path, model="openai/gpt-4.1-mini") as lab:
            label(lab, a[:1], b[:1])
            assert lab.calls == 1
        with make(srv, tmp_path, prompt="two") as lab:
            label(lab, a[:1], b[:1])
            assert lab.calls == 2
        with make(srv, tmp_path) as lab:
            label(lab, b[:1], a[:1])
            assert lab.calls == 1
        # another goal phrase is another prompt text
        lab = VLMLabeler("push the button down", base_url=srv.base_url, api_key_env="TEST_VLM_KEY",
                         cache_dir=tmp_path / "label_cache")
        label(lab, a[:1], b[:1])
        assert lab.calls == 1
        lab.close()


def test_torn_cache_line_is_ignored(tmp_path):
    d = tmp_path / "label_cache"
    d.mkdir()
    (d / "labels.jsonl").write_text('{"key": "abc", "label": 1}\n{"key": "de')
    cache = vlm_labeler.LabelCache(d)
    assert len(cache) == 1 and cache.get("abc")["label"] == 1
    cache.close()


def test_key_never_written_or_logged(tmp_path, monkeypatch, caplog):
    """The key appears in no file of the run directory and in no log line, even when the server echoes it."""
    monkeypatch.setenv("TEST_VLM_KEY", SECRET)

    def respond(body, index, headers):
        echo = headers.get("Authorization", "")
        if index % 4 == 0:
            return Reply(500, {"error": {"code": 500, "message": f"oops, you sent {echo}"}})
        if index % 4 == 1:
            return Reply(200, {"error": {"code": 500, "message": f"oops {echo}"}})
        if index % 4 == 2:
            return Reply(400, {"error": {"code": 400, "message": f"bad request from {echo}"}})
        return Reply(body=chat_body(f"LABEL: 1 ({echo})"))

    run_dir = tmp_path / "run"
    p = argparse.ArgumentParser()
    labelers.add_labeler_args(p)
    args = p.parse_args(["--labeler", "vlm", "--vlm-base-url", "http://127.0.0.1:1/v1", "--api-key-env", "TEST_VLM_KEY",
                         "--vlm-backoff", "0.01", "--vlm-retries", "1", "--vlm-concurrency", "2"])
    caplog.set_level(logging.DEBUG)
    with LocalChatServer(respond) as srv:
        args.vlm_base_url = srv.base_url
        lab = labelers.make_labeler(args, GOAL, run_dir)
        label(lab, *pairs(8))
        (run_dir / "stats.json").write_text(json.dumps(lab.stats()))
        (run_dir / "config.json").write_text(json.dumps(vars(args)))
        text = repr(lab) + str(lab.stats())
        srv.responder = lambda body, i, h: Reply(401, {"error": {"code": 401, "message": f"invalid {h.get('Authorization')}"}})
        with pytest.raises(LabelingStopped) as exc:
            label(lab, *pairs(2, seed=5))
        lab.close()
    assert srv.requests[0]["headers"]["Authorization"] == f"Bearer {SECRET}"  # it was sent...
    files = [f for f in run_dir.rglob("*") if f.is_file()]
    assert files
    for f in files:  # ...and written nowhere
        assert SECRET not in f.read_text(errors="replace"), f
    assert SECRET not in caplog.text and SECRET not in text and SECRET not in str(exc.value)
    assert "***" in str(exc.value)


def test_make_labeler_vlm_defaults(tmp_path, monkeypatch):
    monkeypatch.setenv("OPENROUTER_API_KEY", SECRET)
    p = argparse.ArgumentParser()
    labelers.add_labeler_args(p)
    args = p.parse_args(["--labeler", "vlm"])
    lab = labelers.make_labeler(args, GOAL, tmp_path)
    try:
        assert lab.base_url == "https://openrouter.ai/api/v1" and lab.model == "google/gemma-3-12b-it"
        assert lab.prompt == "one" and lab.concurrency == 40 and lab.timeout == 20.0
        assert lab.cache.dir == tmp_path / "label_cache"
        assert SECRET not in json.dumps(vars(args))
    finally:
        lab.close()
    args = p.parse_args(["--labeler", "vlm", "--label-cache", str(tmp_path / "shared"), "--prompt", "two"])
    lab = labelers.make_labeler(args, GOAL, tmp_path)
    assert lab.cache.dir == tmp_path / "shared" and lab.prompt == "two"
    lab.close()


def test_concurrent_batches_from_threads_are_safe(tmp_path):
    with LocalChatServer(by_index_responder(lambda i: f"LABEL: {i % 2}")) as srv:
        with make(srv, tmp_path, concurrency=8) as lab:
            results = {}

            def work(k):
                a, b = pairs(8, seed=k)
                results[k] = label(lab, a, b).tolist()

            ts = [threading.Thread(target=work, args=(k,)) for k in range(3)]
            [t.start() for t in ts]
            [t.join() for t in ts]
            assert all(results[k] == [i % 2 for i in range(8)] for k in range(3))
            assert lab.calls == 24 and lab.stats()["comparisons"] == 24
