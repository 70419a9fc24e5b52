"""VLMReviewer against the scripted OpenAI-compatible server on 127.0.0.1."""

import base64
import io
import json
import pickle
import socket

import numpy as np
import pytest
from PIL import Image

from pact_rl.collectors.review import ReviewFault, build_requests, review_proposal
from pact_rl.modules.reviewers import VLMReviewer, parse_answer
from tests.collectors.openai_server import (OpenAIServer, Reply, answer, completion_body, request_horizon,
                                            request_images, request_text)

SECRET = "sk-test-Zq81secretvalue"
CAMS = ("top", "right_wrist")


@pytest.fixture
def key_env(monkeypatch):
    monkeypatch.setenv("PACT_TEST_KEY", SECRET)
    return "PACT_TEST_KEY"


def proposal(size=12):
    rng = np.random.default_rng(0)
    cur = {c: rng.integers(0, 256, (3, size, size), dtype=np.uint8) for c in CAMS}
    prev = {c: rng.integers(0, 256, (16, 3, size, size), dtype=np.uint8) for c in CAMS}
    return cur, prev


def request(h=8, inputs="previews"):
    cur, prev = proposal()
    return build_requests(instruction="transfer the red cube", current=cur, previews=prev, inputs=inputs)[h]


def reviewer(server, key_env, **kw):
    kw.setdefault("timeout_s", 2.0)
    return VLMReviewer(server.base_url, "test-model", api_key_env=key_env, **kw)


def decode(url):
    assert url.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1])))).transpose(2, 0, 1)


# ------------------------------------------------------------------------------------- config
def test_config_errors_are_clear(monkeypatch, key_env):
    monkeypatch.delenv("PACT_MISSING_KEY", raising=False)
    with pytest.raises(ValueError, match="PACT_MISSING_KEY is not set"):
        VLMReviewer("http://127.0.0.1:1/v1", "m", api_key_env="PACT_MISSING_KEY")
    monkeypatch.setenv("PACT_EMPTY_KEY", "  ")
    with pytest.raises(ValueError, match="PACT_EMPTY_KEY is empty"):
        VLMReviewer("http://127.0.0.1:1/v1", "m", api_key_env="PACT_EMPTY_KEY")
    for url in ("ftp://host/v1", "http://", "not a url", "http://host:99999/v1", "", "http://h/v1?x=1"):
        with pytest.raises(ValueError, match="base_url"):
            VLMReviewer(url, "m", api_key_env=key_env)
    with pytest.raises(ValueError, match="model"):
        VLMReviewer("http://127.0.0.1:1/v1", " ", api_key_env=key_env)
    for kw, field in [(dict(timeout_s=0), "timeout_s"), (dict(temperature=3), "temperature"),
                      (dict(temperature="0"), "temperature"), (dict(temperature=True), "temperature"),
                      (dict(max_tokens=4), "max_tokens"), (dict(token_field="max_new_tokens"), "token_field"),
                      (dict(image_format="gif"), "image_format"),
                      (dict(response_format="xml"), "response_format"),
                      (dict(extra_headers={"X": 1}), "extra_headers")]:
        with pytest.raises(ValueError, match=field):
            VLMReviewer("http://127.0.0.1:1/v1", "m", api_key_env=key_env, **kw)
    rv = VLMReviewer("http://127.0.0.1:1/v1/", "m", api_key_env=None)  # local server without a key
    assert rv.url == "http://127.0.0.1:1/v1/chat/completions"


# ------------------------------------------------------------------------------------- requests
def test_request_content_and_headers(key_env):
    with OpenAIServer(lambda body, i: answer("approve"), api_key=SECRET) as server:
        rv = reviewer(server, key_env, extra_headers={"X-Org": "lab"})
        req = request(h=8)
        assert rv.review(req).status == "A"
        rec = server.requests[0]
        assert rec.path == "/v1/chat/completions" and rec.headers["Authorization"] == f"Bearer {SECRET}"
        assert rec.headers["X-Org"] == "lab"
        body = rec.body
        assert body["model"] == "test-model"
        # the default request shape: what reasoning models accept (no temperature, the budget as
        # max_completion_tokens, large enough for their reasoning tokens)
        assert "temperature" not in body and "max_tokens" not in body
        assert body["max_completion_tokens"] == 16384
        assert body["response_format"]["type"] == "json_schema"
        schema = body["response_format"]["json_schema"]["schema"]
        assert schema["required"] == ["status", "blocked_checkpoint", "reason"]
        assert body["messages"][0]["role"] == "system" and "collision" in body["messages"][0]["content"]
        text = request_text(body)
        assert "transfer the red cube" in text and request_horizon(body) == 8
        assert "checkpoint 4, camera top" in text and "checkpoint 8, camera right_wrist" in text
        assert "checkpoint 12" not in text
        imgs = request_images(body)
        assert len(imgs) == len(CAMS) * (1 + 8 // 4)
        # order: current per camera, then per checkpoint per camera; pixels survive exactly (PNG)
        expected = [req.current[c] for c in CAMS] + [req.previews[c][i] for i in range(2) for c in CAMS]
        for url, want in zip(imgs, expected):
            np.testing.assert_array_equal(decode(url), want)


def test_current_only_request_has_no_previews(key_env):
    with OpenAIServer(lambda body, i: answer("unknown", 4)) as server:
        a = reviewer(server, key_env).review(request(h=16, inputs="current_only"))
        assert (a.status, a.blocked) == ("U", 4)
        body = server.requests[0].body
        assert len(request_images(body)) == len(CAMS) and "No predicted previews" in request_text(body)


@pytest.mark.parametrize("content,expected", [
    (answer("approve", 8, "fine"), ("A", None, "fine")),  # blocked is dropped for approve
    (answer("reject", 8, "collision"), ("R", 8, "collision")),
    (answer("unknown", None, "unclear"), ("U", None, "unclear")),
    ("```json\n" + answer("reject", 12, "drop") + "\n```", ("R", 12, "drop")),
    ("  ```\n" + answer("approve") + "```  ", ("A", None, "scripted")),
    (answer("reject", 20, "out of range"), ("R", 20, "out of range")),  # the controller maps it to 4
])
def test_answers_parse(key_env, content, expected):
    with OpenAIServer(lambda body, i: content) as server:
        a = reviewer(server, key_env).review(request())
        assert (a.status, a.blocked, a.reason) == expected


@pytest.mark.parametrize("content", [
    '{"status": "maybe", "blocked_checkpoint": null, "reason": "x"}',
    '{"status": "approve", "reason": "x"}',
    '{"status": "approve", "blocked_checkpoint": null, "reason": "x", "extra": 1}',
    '{"status": "reject", "blocked_checkpoint": "8", "reason": "x"}',
    '{"status": "reject", "blocked_checkpoint": true, "reason": "x"}',
    '{"status": "reject", "blocked_checkpoint": 8.0, "reason": "x"}',
    '{"status": "approve", "blocked_checkpoint": null, "reason": 3}',
    '["approve"]', "I approve this proposal.", "", '{"status": "approve"',
])
def test_schema_violations_are_invalid(content):
    with pytest.raises(ReviewFault) as e:
        parse_answer(content)
    assert e.value.kind == "invalid"


def fault_script(kind):
    replies = {
        "http500": Reply(status=500), "http503": Reply(status=503), "http429": Reply(status=429),
        "reset": Reply(reset=True), "slow": Reply(content=answer("approve"), delay_s=1.0),
        "malformed": Reply(body=b'{"choices": [{"message": '), "html": Reply(body=b"<html>oops</html>"),
        "empty": Reply(body=b""), "no_choices": Reply(body=b'{"object": "chat.completion", "choices": []}'),
        "schema": Reply(content='{"verdict": "ok"}'),
        "refusal": Reply(body=json.dumps({"choices": [{"message": {"role": "assistant", "content": None,
                                                                    "refusal": "no"}}]}).encode()),
    }
    return lambda body, i: replies[kind]


FAULTS = [("http500", "transport"), ("http503", "transport"), ("http429", "transport"), ("reset", "transport"),
          ("slow", "timeout"), ("malformed", "invalid"), ("html", "invalid"), ("empty", "invalid"),
          ("no_choices", "invalid"), ("schema", "invalid"), ("refusal", "invalid")]


@pytest.mark.parametrize("fault,kind", FAULTS)
def test_faults_map_to_kinds_and_never_leak_the_key(key_env, fault, kind):
    with OpenAIServer(fault_script(fault), api_key=SECRET) as server:
        rv = reviewer(server, key_env, timeout_s=0.6)
        with pytest.raises(ReviewFault) as e:
            rv.review(request())
        assert e.value.kind == kind
        for text in (str(e.value), repr(e.value), e.value.message, repr(rv), str(rv)):
            assert SECRET not in text
        assert e.value.__cause__ is None  # no chained exception carrying request internals


def test_wrong_key_and_wrong_path_are_transport_errors(monkeypatch, key_env):
    with OpenAIServer(lambda body, i: answer("approve"), api_key="another-key") as server:
        with pytest.raises(ReviewFault, match="HTTP 401") as e:
            reviewer(server, key_env).review(request())
        assert e.value.kind == "transport" and SECRET not in str(e.value)
        bad_path = VLMReviewer(server.base_url + "/extra", "m", api_key_env=key_env, timeout_s=1)
        with pytest.raises(ReviewFault, match="HTTP 404"):
            bad_path.review(request())


def test_key_echoed_by_a_server_is_redacted(key_env):
    def echo(body, i):  # a misbehaving proxy that echoes the request headers in its error body
        return Reply(status=500, body=json.dumps({"error": f"auth header was Bearer {SECRET}"}).encode())

    with OpenAIServer(echo) as server:
        with pytest.raises(ReviewFault) as e:
            reviewer(server, key_env).review(request())
        assert SECRET not in str(e.value) and "[redacted]" in str(e.value)


def test_refused_connection_is_transport(key_env):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    rv = VLMReviewer(f"http://127.0.0.1:{port}/v1", "m", api_key_env=key_env, timeout_s=1)
    with pytest.raises(ReviewFault) as e:
        rv.review(request())
    assert e.value.kind == "transport" and SECRET not in str(e.value)


def test_not_picklable_and_repr_hides_key(key_env):
    rv = VLMReviewer("http://127.0.0.1:1/v1", "m", api_key_env=key_env)
    assert SECRET not in repr(rv) and "PACT_TEST_KEY" in repr(rv)
    with pytest.raises(TypeError, match="not picklable"):
        pickle.dumps(rv)


def test_review_proposal_through_the_server(key_env):
    plan = {4: answer("approve"), 8: answer("approve"), 12: answer("reject", 12, "grasp slips"),
            16: answer("reject", 12, "grasp slips")}
    with OpenAIServer(lambda body, i: plan[request_horizon(body)], api_key=SECRET) as server:
        cur, prev = proposal()
        pr = review_proposal(reviewer(server, key_env), instruction="x", current=cur, previews=prev, deadline_s=5)
        assert pr.k == 8 and pr.exception is None and pr.reasons[12] == "grasp slips"
        assert sorted(request_horizon(r.body) for r in server.requests) == [4, 8, 12, 16]


def test_veto_at_4_cancels_slow_requests_through_the_server(key_env):
    def script(body, i):
        h = request_horizon(body)
        return answer("reject", 4, "misaligned") if h == 4 else Reply(content=answer("approve"), delay_s=1.5)

    with OpenAIServer(script) as server:
        cur, prev = proposal()
        pr = review_proposal(reviewer(server, key_env, timeout_s=3), instruction="x", current=cur,
                             previews=prev, deadline_s=5)
        assert pr.k == 0 and pr.exception is None and pr.cancelled == (8, 12, 16) and pr.latency_s < 1.2


# ------------------------------------------------------------------------- request shapes
@pytest.mark.parametrize("kw,shape,ok", [
    ({}, "reasoning", True),  # the default is what OpenAI's reasoning models accept
    (dict(temperature=1), "reasoning", True),  # their default temperature is accepted
    (dict(token_field="max_tokens"), "reasoning", False),
    (dict(temperature=0), "reasoning", False),
    ({}, "legacy", False),  # an old server that only knows max_tokens
    (dict(token_field="max_tokens", temperature=0), "legacy", True),
    ({}, None, True),
    (dict(token_field="max_tokens", temperature=0), None, True),
])
def test_request_shapes_against_servers_that_check_them(key_env, kw, shape, ok):
    with OpenAIServer(lambda body, i: answer("approve"), api_key=SECRET, shape=shape) as server:
        rv = reviewer(server, key_env, **kw)
        if ok:
            assert rv.review(request()).status == "A" and server.count == 1
            body = server.requests[0].body
            assert body[kw.get("token_field", "max_completion_tokens")] == 16384
            assert body.get("temperature") == kw.get("temperature")
            return
        with pytest.raises(ReviewFault) as e:
            rv.review(request())
        msg = str(e.value)
        assert e.value.kind == "transport" and msg.startswith("transport: HTTP 400 from ") and SECRET not in msg
        # the server's own explanation is in the fault reason, with the parameter it names
        want = {"reasoning": ("'max_tokens' is not supported" if "token_field" in kw
                              else "'temperature' does not support 0"),
                "legacy": "max_completion_tokens: Extra inputs are not permitted"}[shape]
        assert want in msg and "param " in msg, msg


def test_400_body_is_shown_and_redacted(key_env):
    def echo(body, i):
        return Reply(status=400, body=json.dumps({"error": {
            "message": f"Invalid image. (your header was Bearer {SECRET})", "type": "invalid_request_error",
            "param": "messages", "code": "invalid_image"}}).encode())

    with OpenAIServer(echo) as server:
        with pytest.raises(ReviewFault) as e:
            reviewer(server, key_env).review(request())
    msg = str(e.value)
    assert "HTTP 400" in msg and "Invalid image." in msg and "param 'messages'" in msg
    assert "code 'invalid_image'" in msg and SECRET not in msg and "[redacted]" in msg


def test_an_answer_cut_off_by_the_budget_says_so(key_env):
    cut = json.dumps({"choices": [{"index": 0, "finish_reason": "length",
                                   "message": {"role": "assistant", "content": ""}}],
                      "usage": {"completion_tokens": 64, "completion_tokens_details": {"reasoning_tokens": 64}}})
    with OpenAIServer(lambda body, i: Reply(body=cut.encode())) as server:
        with pytest.raises(ReviewFault) as e:
            reviewer(server, key_env, max_tokens=64).review(request())
    assert e.value.kind == "invalid"
    assert "cut off by the completion budget (max_completion_tokens=64; 64 completion tokens, 64 of them " \
           "reasoning tokens)" in str(e.value)


def test_config_and_describe_have_no_secrets(key_env):
    rv = VLMReviewer("http://127.0.0.1:1/v1", "m", api_key_env=key_env, extra_headers={"X-Api-Key": SECRET})
    d = rv.describe()
    assert d["class"] == "VLMReviewer" and d["privileged"] is False
    assert d["config"] == {"url": "http://127.0.0.1:1/v1/chat/completions", "model": "m", "api_key_env": key_env,
                           "timeout_s": 60.0, "temperature": None, "max_tokens": 16384,
                           "token_field": "max_completion_tokens", "image_format": "png",
                           "response_format": "json_schema", "extra_headers": ["X-Api-Key"]}
    assert SECRET not in json.dumps(d) and SECRET not in repr(rv)


def test_completion_body_helper_roundtrips():
    body = json.loads(completion_body(answer("approve")))
    assert parse_answer(body["choices"][0]["message"]["content"]).status == "A"
