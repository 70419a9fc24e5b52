"""Proposal Review reviewers behind one interface (:class:`pact_rl.modules.review_contract.Reviewer`).

* :class:`VLMReviewer` — a vision–language model behind any OpenAI-compatible chat-completions
  server (a hosted API, vLLM, SGLang), reasoning models included. Images go as base64 data URLs;
  the answer is a strict JSON object; HTTP/network problems and unparsable answers raise
  :class:`ReviewFault`; a request whose answer is no longer needed closes its connection.
* :class:`ReplayReviewer` — privileged: restores the simulator at the decision, executes the
  prefix and judges it with the task's own signals (stage, contacts, divergence). An upper bound
  for PR, and the labeller of prefixes for the FA/FR diagnostics (``label_prefixes``).

Images arrive C×H×W uint8 (the TorchRL env layout) and are encoded H×W×C by Pillow.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import http.client
import io
import json
import math
import os
import re
import socket
import threading
import urllib.error
import urllib.parse
import urllib.request
from collections import OrderedDict

import mujoco
import numpy as np

from pact_rl.modules.review_contract import (CHECKPOINTS, CancelToken, ReviewAnswer, ReviewFault, Reviewer,
                                             ReviewRequest)

__all__ = ["ANSWER_SCHEMA", "ReplayReviewer", "SYSTEM_PROMPT", "VLMReviewer", "parse_answer"]

# ----------------------------------------------------------------------------------------- VLM

SYSTEM_PROMPT = """\
You review a robot's proposed motion before it is executed. A world-action model proposed the \
next 16 control steps of a bimanual robot and predicted the camera images after each step. You \
see the task instruction, the current camera images and the predicted preview images at \
checkpoints 4, 8, ... up to the horizon h under review (every camera at each checkpoint).

Decide whether executing the first h steps is safe and makes task-consistent progress. Look for \
visible failures in the previews: object misalignment, an unstable or lost grasp (an object \
slipping or dropping), collisions (arm with arm, arm with table, knocking objects over), and \
implausible transitions (objects or arms jumping, vanishing or deforming). The task need not be \
completed by checkpoint h; steady progress towards it is enough.

Answer with one JSON object and nothing else:
{"status": "approve" | "reject" | "unknown", "blocked_checkpoint": <int or null>, "reason": <str>}
- "approve": the prefix up to h looks safe and consistent with the task; blocked_checkpoint null.
- "reject": a failure is visible; blocked_checkpoint is the earliest checkpoint (4, 8, 12 or 16, \
at most h) whose preview shows it.
- "unknown": the previews do not let you judge; blocked_checkpoint is the earliest checkpoint \
you cannot vouch for (use 4 if unclear).
- "reason": one short sentence naming what you saw."""

ANSWER_SCHEMA = {
    "type": "object",
    "properties": {
        "status": {"type": "string", "enum": ["approve", "reject", "unknown"]},
        "blocked_checkpoint": {"type": ["integer", "null"]},
        "reason": {"type": "string"},
    },
    "required": ["status", "blocked_checkpoint", "reason"],
    "additionalProperties": False,
}
_STATUS = {"approve": "A", "reject": "R", "unknown": "U"}
_FENCE = re.compile(r"^\s*```(?:json|JSON)?\s*\n?(.*?)\n?\s*```\s*$", re.DOTALL)
_RESPONSE_FORMATS = ("json_schema", "json_object", None)


def parse_answer(content) -> ReviewAnswer:
    """The :class:`ReviewAnswer` in an assistant message's content (a JSON object, optionally in a
    Markdown code fence). Anything that does not match :data:`ANSWER_SCHEMA` exactly raises
    ``ReviewFault("invalid")``."""
    if isinstance(content, list):  # content parts: join the text parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if not isinstance(content, str) or not content.strip():
        raise ReviewFault("invalid", f"empty or non-text message content ({type(content).__name__})")
    text = content.strip()
    m = _FENCE.match(text)
    if m:
        text = m.group(1).strip()
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ReviewFault("invalid", f"answer is not JSON ({e.msg} at char {e.pos}): {text[:120]!r}") from None
    if not isinstance(obj, dict):
        raise ReviewFault("invalid", f"answer must be a JSON object, got {type(obj).__name__}")
    keys = set(obj)
    want = set(ANSWER_SCHEMA["required"])
    if keys != want:
        raise ReviewFault("invalid", f"answer keys must be exactly {sorted(want)}, got {sorted(keys)}")
    status, blocked, reason = obj["status"], obj["blocked_checkpoint"], obj["reason"]
    if status not in _STATUS:
        raise ReviewFault("invalid", f"status must be one of {list(_STATUS)}, got {status!r}")
    if blocked is not None and (isinstance(blocked, bool) or not isinstance(blocked, int)):
        raise ReviewFault("invalid", f"blocked_checkpoint must be an integer or null, got {blocked!r}")
    if not isinstance(reason, str):
        raise ReviewFault("invalid", f"reason must be a string, got {type(reason).__name__}")
    code = _STATUS[status]
    return ReviewAnswer(status=code, blocked=None if code == "A" else blocked, reason=reason)


def _encode_image(frame: np.ndarray, fmt: str) -> str:
    """uint8 ``[3, H, W]`` → ``data:image/<fmt>;base64,...``."""
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(frame.transpose(1, 2, 0)))
    if fmt == "png":
        img.save(buf, format="PNG")
    else:
        img.save(buf, format="JPEG", quality=90)
    return f"data:image/{fmt};base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


class _Connections:
    """The sockets one HTTP request opened, so that another thread can abort it: shutting a socket
    down wakes the blocked ``recv`` at once (``close`` alone may not)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self.aborted = False

    def create_connection(self, *args, **kwargs) -> socket.socket:
        sock = socket.create_connection(*args, **kwargs)
        with self._lock:
            self._sockets.append(sock)
            aborted = self.aborted
        if aborted:  # cancelled while connecting: do not send the request
            _shutdown(sock)
        return sock

    def abort(self) -> None:
        with self._lock:
            self.aborted = True
            sockets = list(self._sockets)
        for sock in sockets:
            _shutdown(sock)


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:  # already closed or never connected
        pass


class _TrackedHTTPConnection(http.client.HTTPConnection):
    def __init__(self, *args, connections: _Connections, **kwargs):
        super().__init__(*args, **kwargs)
        self._create_connection = connections.create_connection


class _TrackedHTTPSConnection(http.client.HTTPSConnection):
    def __init__(self, *args, connections: _Connections, **kwargs):
        super().__init__(*args, **kwargs)
        self._create_connection = connections.create_connection  # the TCP socket under TLS


class _TrackingHandler:
    """Mixin for urllib's HTTP(S) handlers: their connections register with ``_Connections``."""

    _TRACKED = {http.client.HTTPConnection: _TrackedHTTPConnection,
                http.client.HTTPSConnection: _TrackedHTTPSConnection}

    def __init__(self, connections: _Connections):
        super().__init__()
        self._connections = connections

    def do_open(self, http_class, req, **kwargs):
        tracked = functools.partial(self._TRACKED.get(http_class, http_class), connections=self._connections)
        return super().do_open(tracked, req, **kwargs)


class _HTTPHandler(_TrackingHandler, urllib.request.HTTPHandler):
    pass


class _HTTPSHandler(_TrackingHandler, urllib.request.HTTPSHandler):
    pass


def _error_detail(raw: bytes) -> str:
    """The readable part of an HTTP error body: an OpenAI-style ``{"error": {"message", "param",
    "code"}}`` object as ``message (param ..., code ...)``, anything else as its first 1,000
    characters."""
    text = raw.decode("utf-8", "replace").strip()
    try:
        obj = json.loads(text)
    except json.JSONDecodeError:
        return text[:1000]
    err = obj.get("error", obj) if isinstance(obj, dict) else obj
    if isinstance(err, dict) and isinstance(err.get("message"), str):
        extra = ", ".join(f"{k} {err[k]!r}" for k in ("param", "code", "type") if err.get(k))
        return err["message"][:1000] + (f" ({extra})" if extra else "")
    return (err if isinstance(err, str) else json.dumps(err))[:1000]


class VLMReviewer(Reviewer):
    """A reviewer behind an OpenAI-compatible ``/chat/completions`` endpoint.

    The default request is what current OpenAI-compatible servers accept from every model,
    reasoning models included (OpenAI's GPT-5 / o-series reject ``max_tokens`` and any
    non-default ``temperature`` with HTTP 400, and count their reasoning tokens against the
    completion budget): the budget goes as ``max_completion_tokens`` (also accepted by vLLM and
    SGLang) and no ``temperature`` is sent. Older servers that only know ``max_tokens`` take
    ``token_field="max_tokens"``; deterministic decoding on a non-reasoning model takes
    ``temperature=0``.

    Args:
        base_url: the API root, e.g. ``"https://api.openai.com/v1"`` or ``"http://127.0.0.1:8000/v1"``;
            requests go to ``{base_url}/chat/completions``.
        model: the model name the server expects.
        api_key_env: the environment variable holding the API key (read once, here), or ``None``
            for local servers that need none. The key is sent only in the ``Authorization``
            header; it never appears in ``repr``, error messages or anything this class writes.
        timeout_s: socket timeout of one request (connect and each read). Inside
            :func:`~pact_rl.collectors.review.review_proposal` it is capped by the time left to
            the request's deadline, so it never exceeds the review deadline; when the answer is no
            longer needed (veto at 4, deadline passed) the connection is closed at once.
        temperature: sampling temperature sent with every request, or ``None`` (default) to send
            none and use the server's default — the only setting reasoning models accept.
        max_tokens: the completion budget (visible answer plus any reasoning tokens). The default,
            16,384, leaves a reasoning model room to think before its short JSON answer; a server
            whose context is smaller rejects it with HTTP 400 (the fault reason says so): lower it.
        token_field: the request field the budget goes in: ``"max_completion_tokens"`` (default:
            OpenAI, vLLM, SGLang) or ``"max_tokens"`` (older servers).
        image_format: ``"png"`` (lossless, default) or ``"jpeg"``.
        extra_headers: further HTTP headers (e.g. an organization id); their values are never
            written out (only their names).
        response_format: ``"json_schema"`` (strict schema, OpenAI/vLLM/SGLang), ``"json_object"``
            or ``None`` (servers without structured output); answers are parsed defensively in
            every case.

    Raises:
        ValueError: at construction, for a URL that is not http(s)://host[:port][/path], an empty
        model, an unset or empty API key variable, or a bad option — before any episode starts.

    Examples:
        >>> rv = VLMReviewer("http://127.0.0.1:8000/v1", "qwen3-vl", api_key_env=None, timeout_s=30)
        >>> rv
        VLMReviewer(url='http://127.0.0.1:8000/v1/chat/completions', model='qwen3-vl', api_key=none, timeout_s=30, temperature=None, max_tokens=16384, token_field='max_completion_tokens', image_format='png', response_format='json_schema', extra_headers=[])
    """

    TOKEN_FIELDS = ("max_completion_tokens", "max_tokens")

    def __init__(self, base_url: str, model: str, *, api_key_env: str | None = "OPENAI_API_KEY",
                 timeout_s: float = 60.0, temperature: float | None = None, max_tokens: int = 16384,
                 token_field: str = "max_completion_tokens", image_format: str = "png",
                 extra_headers: dict[str, str] | None = None, response_format: str | None = "json_schema"):
        if not isinstance(base_url, str) or not base_url.strip():
            raise ValueError(f"base_url: expected an http(s) URL such as 'http://127.0.0.1:8000/v1', got {base_url!r}")
        parts = urllib.parse.urlsplit(base_url.strip())
        try:
            port = parts.port
        except ValueError as e:
            raise ValueError(f"base_url: bad port in {base_url!r} ({e})") from None
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"base_url: expected http://host[:port][/path] or https://..., got {base_url!r}")
        if parts.query or parts.fragment:
            raise ValueError(f"base_url: expected no query or fragment, got {base_url!r}")
        del port
        if not isinstance(model, str) or not model.strip():
            raise ValueError(f"model: expected a non-empty model name, got {model!r}")
        if api_key_env is None:
            key = None
        else:
            if not isinstance(api_key_env, str) or not api_key_env:
                raise ValueError(f"api_key_env: expected an environment variable name or None, got {api_key_env!r}")
            key = os.environ.get(api_key_env)
            if not key or not key.strip():
                raise ValueError(f"api_key_env: the environment variable {api_key_env} is "
                                 f"{'empty' if key is not None else 'not set'}; set it to the API key, "
                                 f"or pass api_key_env=None (--api-key-env none) for a server that needs no key")
            key = key.strip()
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not timeout_s > 0:
            raise ValueError(f"timeout_s: expected a positive number of seconds, got {timeout_s!r}")
        if temperature is not None and (isinstance(temperature, bool) or not isinstance(temperature, (int, float))
                                        or not 0 <= temperature <= 2):
            raise ValueError(f"temperature: expected None (the server's default) or a number in [0, 2], "
                             f"got {temperature!r}")
        if isinstance(max_tokens, bool) or not isinstance(max_tokens, int) or max_tokens < 16:
            raise ValueError(f"max_tokens: expected an int >= 16 (room for the JSON answer), got {max_tokens!r}")
        if token_field not in self.TOKEN_FIELDS:
            raise ValueError(f"token_field: expected one of {list(self.TOKEN_FIELDS)}, got {token_field!r}")
        if image_format not in ("png", "jpeg"):
            raise ValueError(f"image_format: expected 'png' or 'jpeg', got {image_format!r}")
        if response_format not in _RESPONSE_FORMATS:
            raise ValueError(f"response_format: expected one of {list(_RESPONSE_FORMATS)}, got {response_format!r}")
        headers = dict(extra_headers or {})
        for k, v in headers.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ValueError(f"extra_headers: expected str -> str, got {type(k).__name__} -> {type(v).__name__}")
        self.url = base_url.strip().rstrip("/") + "/chat/completions"
        self.model = model
        self.api_key_env = api_key_env
        self.timeout_s = float(timeout_s)
        self.temperature = None if temperature is None else float(temperature)
        self.max_tokens = max_tokens
        self.token_field = token_field
        self.image_format = image_format
        self.response_format = response_format
        self._extra_headers = headers
        self.__key = key  # name-mangled; only _headers() reads it
        # No proxies for loopback servers (a local vLLM must not go through $http_proxy).
        self._no_proxy = parts.hostname in ("127.0.0.1", "localhost", "::1")

    def __repr__(self) -> str:
        key = "none" if self.__key is None else f"from ${self.api_key_env}"
        temperature = "None" if self.temperature is None else f"{self.temperature:g}"
        return (f"VLMReviewer(url={self.url!r}, model={self.model!r}, api_key={key}, "
                f"timeout_s={self.timeout_s:g}, temperature={temperature}, "
                f"max_tokens={self.max_tokens}, token_field={self.token_field!r}, "
                f"image_format={self.image_format!r}, response_format={self.response_format!r}, "
                f"extra_headers={sorted(self._extra_headers)})")

    __str__ = __repr__

    def __reduce__(self):  # never pickle the key
        raise TypeError("VLMReviewer is not picklable (it holds an API key); build it in the worker")

    def config(self) -> dict:
        """The configuration without secrets: the key's variable name, never the key; header
        names, never their values."""
        return {"url": self.url, "model": self.model, "api_key_env": self.api_key_env,
                "timeout_s": self.timeout_s, "temperature": self.temperature, "max_tokens": self.max_tokens,
                "token_field": self.token_field, "image_format": self.image_format,
                "response_format": self.response_format, "extra_headers": sorted(self._extra_headers)}

    def _headers(self) -> dict[str, str]:
        h = {"Content-Type": "application/json", "Accept": "application/json", **self._extra_headers}
        if self.__key is not None:
            h["Authorization"] = f"Bearer {self.__key}"
        return h

    def _redact(self, text: str) -> str:
        return text.replace(self.__key, "[redacted]") if self.__key else text

    # ------------------------------------------------------------------ request
    def messages(self, request: ReviewRequest) -> list[dict]:
        """The chat messages of ``request``: the system prompt, then one user message listing the
        instruction, the current frames per camera and the previews per checkpoint per camera."""
        h = request.horizon
        fmt = self.image_format
        parts: list[dict] = [{"type": "text", "text": f"Instruction: {request.instruction}"},
                             {"type": "text", "text": "Current observation:"}]
        for cam, frame in request.current.items():
            parts.append({"type": "text", "text": f"current, camera {cam}:"})
            parts.append({"type": "image_url", "image_url": {"url": _encode_image(frame, fmt)}})
        n_prev = min(len(v) for v in request.previews.values()) if request.previews else 0
        if n_prev == 0:
            parts.append({"type": "text", "text": "No predicted previews are provided; judge from the "
                                                  "current observation and the instruction alone."})
        for i in range(n_prev):
            c = CHECKPOINTS[i]
            parts.append({"type": "text", "text": f"Predicted preview at checkpoint {c} (after step {c}):"})
            for cam, frames in request.previews.items():
                parts.append({"type": "text", "text": f"checkpoint {c}, camera {cam}:"})
                parts.append({"type": "image_url", "image_url": {"url": _encode_image(frames[i], fmt)}})
        parts.append({"type": "text", "text":
                      f"Review the prefix of the first h = {h} steps (checkpoints "
                      f"{', '.join(str(c) for c in CHECKPOINTS if c <= h)}). Answer with the JSON object only."})
        return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": parts}]

    def payload(self, request: ReviewRequest) -> dict:
        """The JSON request body: model, messages, the budget under ``token_field``, ``temperature``
        unless None, and the response format."""
        body = {"model": self.model, "messages": self.messages(request), self.token_field: self.max_tokens}
        if self.temperature is not None:
            body["temperature"] = self.temperature
        if self.response_format == "json_schema":
            body["response_format"] = {"type": "json_schema", "json_schema": {
                "name": "proposal_review", "strict": True, "schema": ANSWER_SCHEMA}}
        elif self.response_format == "json_object":
            body["response_format"] = {"type": "json_object"}
        return body

    def review(self, request: ReviewRequest) -> ReviewAnswer:
        return self.review_cancellable(request, CancelToken())

    def review_cancellable(self, request: ReviewRequest, token: CancelToken) -> ReviewAnswer:
        """One request; its socket timeout is ``min(timeout_s, time left to token's deadline)``,
        and cancelling ``token`` closes the connection (the server sees the client go away)."""
        timeout = self.timeout_s
        remaining = token.remaining()
        if remaining is not None:
            if remaining <= 0:
                raise ReviewFault("timeout", f"the review deadline passed before the request to {self.url} was sent")
            timeout = min(timeout, remaining)
        if token.cancelled:
            raise ReviewFault("transport", f"aborted before sending: {token.reason}")
        data = json.dumps(self.payload(request)).encode("utf-8")
        req = urllib.request.Request(self.url, data=data, headers=self._headers(), method="POST")
        connections = _Connections()
        handlers = [_HTTPHandler(connections), _HTTPSHandler(connections)]
        if self._no_proxy:
            handlers.insert(0, urllib.request.ProxyHandler({}))
        opener = urllib.request.build_opener(*handlers)
        unregister = token.on_cancel(connections.abort)
        try:
            return self._answer(self._post(opener, req, timeout))
        except ReviewFault:
            if connections.aborted:  # our own abort broke the exchange: say so, not what it looked like
                raise ReviewFault("transport", f"aborted: {token.reason}") from None
            raise
        finally:
            unregister()

    def _post(self, opener, req, timeout: float) -> bytes:
        try:
            with opener.open(req, timeout=timeout) as resp:
                return resp.read()
        except urllib.error.HTTPError as e:
            try:
                detail = _error_detail(e.read(4096))
            except Exception:  # the body itself may be broken
                detail = ""
            e.close()
            raise ReviewFault("transport", self._redact(f"HTTP {e.code} from {self.url}: {detail}")) from None
        except urllib.error.URLError as e:
            if isinstance(e.reason, (socket.timeout, TimeoutError)):
                raise ReviewFault("timeout", f"no connection to {self.url} within {timeout:g} s") from None
            raise ReviewFault("transport", self._redact(f"cannot reach {self.url}: {e.reason}")) from None
        except (socket.timeout, TimeoutError):
            raise ReviewFault("timeout", f"no answer from {self.url} within {timeout:g} s") from None
        except (OSError, http.client.HTTPException) as e:  # reset, refused, broken status line, ...
            raise ReviewFault("transport", self._redact(f"{type(e).__name__} from {self.url}: {e}")) from None

    def _answer(self, raw: bytes) -> ReviewAnswer:
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise ReviewFault("invalid", f"response body is not JSON: {raw[:120]!r}") from None
        try:
            choice = body["choices"][0]
            message = choice["message"]
        except (KeyError, IndexError, TypeError):
            raise ReviewFault("invalid", f"response is not a chat completion (no choices[0].message): "
                                         f"{self._redact(str(body))[:160]}") from None
        if not isinstance(message, dict):
            raise ReviewFault("invalid", f"choices[0].message must be an object, got {type(message).__name__}")
        if message.get("refusal"):
            raise ReviewFault("invalid", f"the model refused: {str(message['refusal'])[:160]!r}")
        content = message.get("content")
        if isinstance(choice, dict) and choice.get("finish_reason") == "length" and not content:
            usage = body.get("usage") if isinstance(body.get("usage"), dict) else {}
            details = usage.get("completion_tokens_details")
            reasoning = details.get("reasoning_tokens") if isinstance(details, dict) else None
            spent = "" if reasoning is None else f", {reasoning} of them reasoning tokens"
            raise ReviewFault("invalid", f"the answer was cut off by the completion budget "
                                         f"({self.token_field}={self.max_tokens}; "
                                         f"{usage.get('completion_tokens', '?')} completion tokens{spent}); "
                                         f"raise max_tokens")
        return parse_answer(content)


# -------------------------------------------------------------------------------------- replay

_FINGER_SUFFIXES = ("/10_left_gripper_finger", "/10_right_gripper_finger")


def _ceil_checkpoint(step: int) -> int:
    """The first checkpoint at or after control step ``step`` (1-based) of the chunk."""
    return CHECKPOINTS[0] * math.ceil(step / CHECKPOINTS[0])


class _Scene:
    """Geom/body categories of one compiled model (arms, fingers, table, task objects)."""

    def __init__(self, env):
        m = env.physics.model.ptr
        names = [m.geom(i).name for i in range(m.ngeom)]
        side = np.zeros(m.ngeom, np.int8)  # 1 left arm, 2 right arm
        for i, n in enumerate(names):
            if n.startswith("vx300s_left/"):
                side[i] = 1
            elif n.startswith("vx300s_right/"):
                side[i] = 2
        self.side = side
        self.table = np.array([n == "table" for n in names])
        self.finger = np.array([n.startswith("vx300s_") and n.endswith(_FINGER_SUFFIXES) for n in names])
        free = [m.jnt_bodyid[j] for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.objects = np.array([b for b in free if not m.body(b).name.startswith("distractor_")], int)
        free_j = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                  and not m.body(m.jnt_bodyid[j]).name.startswith("distractor_")]
        self.obj_vz_dof = np.array([m.jnt_dofadr[j] + 2 for j in free_j], int)  # world-frame z velocity
        self.geom_body = m.geom_bodyid.copy()
        self.grippers = np.array([m.body(f"vx300s_{s}/gripper_link").id for s in ("left", "right")])


class _Trace:
    """What one replay of a chunk showed, step by step (index 0 = the decision state)."""

    def __init__(self):
        self.stage: list[int] = []
        self.diverged: list[bool] = []
        self.pen_arm_arm: list[float] = []
        self.pen_arm_table: list[float] = []
        self.obj_pos: list[np.ndarray] = []  # [n_obj, 3]
        self.obj_finger: list[np.ndarray] = []  # bool [n_obj]: touching any finger
        self.grip_pos: list[np.ndarray] = []  # [2, 3]
        self.grip_open: list[np.ndarray] = []  # [2] normalized opening
        self.obj_vz0 = np.zeros(0)  # [n_obj] vertical velocity at the decision state (m/s)
        self.max_stage = 0
        self.ended = False  # the episode ended (success or divergence) before the chunk's end
        self.stride = 1  # env steps per policy step: checkpoint h ends at env step h * stride
        self.privileged: dict | None = None  # the checked request facts (ReplayReviewer.trace sets them)

    @property
    def n_steps(self) -> int:
        return len(self.stage) - 1


class ReplayReviewer(Reviewer):
    """The privileged simulator-replay reviewer (and prefix labeller for the diagnostics).

    It restores the snapshot in ``request.privileged`` on a private :class:`SimReplayer` (one per
    ``(task, variant, action_mode, instructions)``, no cameras), executes the proposed chunk and
    judges the prefix of the first h actions with these predicates, checked per control step
    s = 1..h in this order (the first failing step s gives ``blocked`` = the first checkpoint ≥ s):

    1. **divergence** — the physics diverged (the env's ``diverged`` flag) → R;
    2. **collision** — a contact between geoms of the two arms (arm–arm) or between an arm and the
       table (arm–table) → R when its depth at step s (the deepest contact of that kind) exceeds a
       baseline by more than ``collision_threshold`` metres. ``collision_baseline`` sets the
       baseline:

       * ``"hold"`` (default) — the deeper of the contact at the decision state (step 0) and the
         contact at the same step s of the **hold counterfactual**: the same decision state
         replayed for the same 16·S env steps with the actuator targets held where they are (the
         last executed command repeated, what PR's ``on_exhausted="hold"`` fallback does; replayed
         once per decision state and cached, and only when a contact exceeds the threshold above
         the decision state's: a chunk without contacts costs no second replay);
       * ``"start"`` — the contact at the decision state;
       * ``"none"`` — 0: the absolute depth (the rule before the baseline; an arm–arm contact that
         is already 2 mm deep at the decision state vetoes every proposal).

       Why a baseline: a contact present at the decision state is not the proposal's failure. In
       ``transfer_cube`` the two grippers meet by design at the hand-over, and a policy (or the
       scripted expert plus 0.02 rad of noise) arrives there with the fingers 2–9 mm into each
       other: under ``"none"`` every resample was vetoed at step 1–3 and the episode aborted
       (7 of the 11 retry-exhausted episodes of 100 seeds of the shipped policy). ``"start"``
       exempts a contact that is already as deep; ``"hold"`` also exempts one that is
       *unavoidable* — the arms were already closing in at step 0 and doing nothing would press
       them as deep — and counts only what the proposal adds over the better of the two
       alternatives the robot has (stay where it was handed the state, or hold the command).
       The contacts compared are the deepest of each kind at that step, whatever geoms touch.
       (Scripted experts stay below 0.6 mm — finger-to-finger hand-overs — so the 2 mm default
       separates grazing from crashes; joint noise of 0.15 rad gives 17–90 mm.);
    3. **drop** (``drop_check``) — the task's stage falls below the highest stage reached so far
       in the prefix (decision state included) *while* an object that touched a finger earlier in
       the prefix has touched no finger for the last ``drop_steps`` steps (default 3: a grasp that
       slips and catches the object again within two steps is not a drop) and fell faster than
       ``drop_speed`` m/s over them → R, at the step that confirms it. An object already
       falling faster than ``drop_speed`` at the decision state was released by an earlier chunk: its
       fall is not this proposal's drop (no proposal can undo it, and vetoing every resample would
       abort the episode), unless a finger touches it again during the prefix. With
       ``drop_baseline="hold"`` (default) an object that the hold counterfactual drops too, by the
       same rule within its 16·S steps, was already lost at the decision state (a slipping grasp)
       and its drop is not counted either; ``drop_baseline="start"`` is the rule without that
       exemption. Both halves are
       needed: stage flicker during hand-overs, and deliberate releases over a bin (stage does not
       fall), are not drops. A prop dropped mid-air in ``sorting`` lowers no stage and is not
       detected (it then fails the progress test at most);
    4. **progress** (``progress_required``) — unless the task is already successful, the chunk's
       steps before its first failure (all 16 if none) must show progress: the stage increased, or
       an arm's gripper came closer to its nearest task object by ``progress_margin`` m, or a task
       object that touched a finger moved by ``progress_margin`` m, or a gripper opened/closed by
       ``GRIP_MARGIN`` (normalized). These are generic, task-agnostic proxies for "the manipulated
       object's distance to its stage goal decreased". Progress is judged over the chunk, not the
       prefix alone (a 4-step prefix that starts a grasp is part of progress; a privileged
       look-ahead the failure predicates never use), so labels are monotone in h. No progress → U
       blocked at 4 for every h (nothing in the chunk can be vouched for; the controller treats U
       like R, and the diagnostics count it as failed).

    Otherwise A. ``reason`` names the predicate, the step, the measured value and what it was
    compared to (a collision: its depth, the baseline's parts and the threshold); an A whose
    prefix had a contact or a drop the baseline exempted says so after ``"not counted:"``. Steps
    in reasons are env steps of the chunk, 1-based (policy step j ends at env step j·S). A chunk
    that ends the episode early by success is judged on the steps it ran.
    """

    GRIP_MARGIN = 0.1
    COLLISION_BASELINES = ("hold", "start", "none")
    DROP_BASELINES = ("hold", "start")
    privileged = True  # it replays the proposal in a simulator: state no deployed reviewer has

    def __init__(self, *, progress_required: bool = True, collision_threshold: float = 0.002,
                 drop_check: bool = True, drop_speed: float = 0.05, drop_steps: int = 3,
                 progress_margin: float = 0.005, collision_baseline: str = "hold",
                 drop_baseline: str = "hold", cache_size: int = 64):
        for name, v in (("collision_threshold", collision_threshold), ("drop_speed", drop_speed),
                        ("progress_margin", progress_margin)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        for name, v, choices in (("collision_baseline", collision_baseline, self.COLLISION_BASELINES),
                                 ("drop_baseline", drop_baseline, self.DROP_BASELINES)):
            if v not in choices:
                raise ValueError(f"{name}: expected one of {list(choices)}, got {v!r}")
        self.progress_required = bool(progress_required)
        self.collision_threshold = float(collision_threshold)
        self.collision_baseline = collision_baseline
        self.drop_check = bool(drop_check)
        self.drop_baseline = drop_baseline
        self.drop_speed = float(drop_speed)
        if isinstance(drop_steps, bool) or not isinstance(drop_steps, int) or drop_steps < 1:
            raise ValueError(f"drop_steps: expected an int >= 1, got {drop_steps!r}")
        self.drop_steps = drop_steps
        self.progress_margin = float(progress_margin)
        self._replayers: dict[tuple, tuple] = {}  # config -> (SimReplayer, _Scene, lock)
        self._lock = threading.Lock()
        self._cache: OrderedDict[str, _Trace] = OrderedDict()
        self._holds: OrderedDict[str, _Trace] = OrderedDict()  # decision state -> hold counterfactual
        self._cache_size = int(cache_size)

    def config(self) -> dict:
        return {"progress_required": self.progress_required, "collision_threshold": self.collision_threshold,
                "drop_check": self.drop_check, "drop_speed": self.drop_speed, "drop_steps": self.drop_steps,
                "progress_margin": self.progress_margin, "collision_baseline": self.collision_baseline,
                "drop_baseline": self.drop_baseline}

    def __repr__(self) -> str:
        return (f"ReplayReviewer(progress_required={self.progress_required}, "
                f"collision_threshold={self.collision_threshold:g}, drop_check={self.drop_check}, "
                f"drop_speed={self.drop_speed:g}, drop_steps={self.drop_steps}, "
                f"progress_margin={self.progress_margin:g}, collision_baseline={self.collision_baseline!r}, "
                f"drop_baseline={self.drop_baseline!r})")

    # ------------------------------------------------------------------ inputs
    @staticmethod
    def _check_privileged(p) -> dict:
        if p is None:
            raise ValueError("ReplayReviewer needs request.privileged (task, variant, action_mode, "
                             "episode_seed, sim_state, step, actions); the request has none")
        if not isinstance(p, dict):
            raise TypeError(f"privileged: expected a dict, got {type(p).__name__}")
        missing = [k for k in ("task", "variant", "action_mode", "episode_seed", "sim_state", "step", "actions")
                   if k not in p]
        if missing:
            raise ValueError(f"privileged: missing keys {missing}")
        stride = p.get("action_stride", 1)
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"privileged['action_stride']: expected an int >= 1, got {stride!r}")
        actions = np.asarray(p["actions"], dtype=np.float64)
        if actions.ndim != 2 or actions.shape[0] != CHECKPOINTS[-1] * stride:
            raise ValueError(f"privileged['actions']: expected the env-rate commands of the proposal "
                             f"[16 * action_stride = {CHECKPOINTS[-1] * stride}, d_a], got shape {list(actions.shape)}")
        return dict(p, actions=actions, action_stride=int(stride),
                    sim_state=np.asarray(p["sim_state"], dtype=np.float64))

    def _replayer(self, p: dict):
        from pact_rl.envs.replay import SimReplayer

        cfg = (p["task"], p["variant"], p["action_mode"], p.get("instructions", "train"))
        with self._lock:
            if cfg not in self._replayers:
                rep = SimReplayer(cfg[0], variant=cfg[1], action_mode=cfg[2], instructions=cfg[3],
                                  cameras=(), max_steps=10**9)  # never truncate a replay
                self._replayers[cfg] = (rep, _Scene(rep.env), threading.Lock())
            return self._replayers[cfg]

    @staticmethod
    def _key(p: dict, *, actions: bool = True) -> str:
        """The content key of a chunk (``actions=False``: of its decision state and length)."""
        h = hashlib.sha1()
        for k in ("task", "variant", "action_mode", "episode_seed", "step", "action_stride"):
            h.update(repr(p[k] if not hasattr(p[k], "item") else np.asarray(p[k]).tolist()).encode())
        h.update(repr(p.get("instructions", "train")).encode())
        h.update(p["sim_state"].tobytes())
        if actions:
            h.update(p["actions"].tobytes())
        else:
            h.update(repr(p["actions"].shape).encode())
        return h.hexdigest()

    # ------------------------------------------------------------------ replay
    def _observe(self, env, scene: _Scene, obs, tr: _Trace) -> None:
        d = env.physics.data.ptr
        tr.stage.append(int(obs["stage"]))
        tr.diverged.append(bool(obs["diverged"]))
        aa = at = 0.0
        touch = np.zeros(len(scene.objects), bool)
        if d.ncon:
            g1, g2 = d.contact.geom1[: d.ncon], d.contact.geom2[: d.ncon]
            pen = -d.contact.dist[: d.ncon]
            s1, s2 = scene.side[g1], scene.side[g2]
            m_aa = (s1 > 0) & (s2 > 0) & (s1 != s2)
            m_at = ((s1 > 0) & scene.table[g2]) | ((s2 > 0) & scene.table[g1])
            aa = float(pen[m_aa].max(initial=0.0))
            at = float(pen[m_at].max(initial=0.0))
            b1, b2 = scene.geom_body[g1], scene.geom_body[g2]
            f1, f2 = scene.finger[g1], scene.finger[g2]
            for i, b in enumerate(scene.objects):
                touch[i] = bool(np.any((f1 & (b2 == b)) | (f2 & (b1 == b))))
        tr.pen_arm_arm.append(aa)
        tr.pen_arm_table.append(at)
        tr.obj_finger.append(touch)
        tr.obj_pos.append(d.xpos[scene.objects].copy())
        tr.grip_pos.append(d.xpos[scene.grippers].copy())
        state = np.asarray(obs["state"])
        tr.grip_open.append(np.array([state[6], state[13]]))

    def _cached(self, cache: OrderedDict, key: str, p: dict, replay) -> _Trace:
        """``cache[key]``, or ``replay(rep, scene, p)`` on the replayer of ``p`` (one replay per
        key, whatever threads ask for it at once)."""
        with self._lock:
            if key in cache:
                cache.move_to_end(key)
                return cache[key]
        rep, scene, lock = self._replayer(p)
        with lock:
            with self._lock:  # another thread may have replayed it meanwhile
                if key in cache:
                    return cache[key]
            tr = replay(rep, scene, p)
        with self._lock:
            cache[key] = tr
            while len(cache) > self._cache_size:
                cache.popitem(last=False)
        return tr

    def _replay(self, rep, scene: _Scene, p: dict, actions) -> _Trace:
        """Restore the decision state of ``p`` and step through ``actions`` (``None``: hold the
        actuator targets of the decision state for as many steps as ``p`` has actions)."""
        tr = _Trace()
        tr.max_stage = rep.env.task.max_stage
        tr.stride = p["action_stride"]
        ts = rep.restore(p["episode_seed"], p["sim_state"], p["step"])
        self._observe(rep.env, scene, ts.observation, tr)
        tr.obj_vz0 = rep.env.physics.data.qvel[scene.obj_vz_dof].copy()
        if tr.stage[0] >= tr.max_stage or tr.diverged[0]:
            return tr
        task = rep.env.task
        if actions is None:
            # the restored integration state holds the actuator targets (MuJoCo's ctrl) the last
            # executed command set: skipping the task's command -> ctrl mapping holds exactly them
            task.before_step = lambda action, physics: None
        try:
            for a in (p["actions"] if actions is None else actions):  # the contacts are read from the live physics
                ts = rep.env.step(a)
                self._observe(rep.env, scene, ts.observation, tr)
                if ts.last():
                    tr.ended = True
                    break
        finally:
            if actions is None:
                del task.before_step  # back to the class's method
        return tr

    def trace(self, privileged: dict) -> _Trace:
        """Replay the whole 16-action chunk once (cached by its content) and record the signals."""
        p = self._check_privileged(privileged)
        tr = self._cached(self._cache, self._key(p), p, lambda rep, scene, q: self._replay(rep, scene, q, q["actions"]))
        tr.privileged = p  # for the hold counterfactual, replayed when a baseline needs it
        return tr

    def hold_trace(self, privileged: dict) -> _Trace:
        """The hold counterfactual of a decision state: the same state replayed for the chunk's
        16·S env steps with the actuator targets held (the last executed command repeated),
        cached per decision state (every resample of a decision shares it)."""
        p = self._check_privileged(privileged)
        return self._cached(self._holds, self._key(p, actions=False), p,
                            lambda rep, scene, q: self._replay(rep, scene, q, None))

    # ------------------------------------------------------------------ judging
    def _hold(self, tr: _Trace) -> _Trace | None:
        p = getattr(tr, "privileged", None)
        return None if p is None else self.hold_trace(p)

    def _drops(self, tr: _Trace):
        """Per step s (1-based; index 0 unused): the objects whose drop the rule confirms at s."""
        from pact_rl.envs.constants import CONTROL_DT

        n_obj = len(tr.obj_finger[0])
        # an object already falling at the decision state was released before this proposal: its
        # fall is not this proposal's drop (unless a finger touches it again during the prefix)
        already = tr.obj_vz0 < -self.drop_speed if len(tr.obj_vz0) == n_obj else np.zeros(n_obj, bool)
        ever_held = tr.obj_finger[0] & ~already
        best = tr.stage[0]
        out = [np.zeros(n_obj, bool)]
        for s in range(1, tr.n_steps + 1):
            falling = np.zeros(n_obj, bool)
            if tr.stage[s] < best and s >= self.drop_steps:
                w = self.drop_steps  # released for w consecutive steps and falling over them
                free = ~np.stack(tr.obj_finger[s - w + 1: s + 1]).any(0)
                vz = (tr.obj_pos[s][:, 2] - tr.obj_pos[s - w][:, 2]) / (w * CONTROL_DT)
                falling = ever_held & free & (vz < -self.drop_speed)
            out.append(falling)
            best = max(best, tr.stage[s])
            ever_held |= tr.obj_finger[s]
        return out

    def _collision(self, tr: _Trace, s: int, kind: str, name: str, hold):
        """``(reason, note)`` for the deepest ``kind`` contact (trace field ``name``) at step
        ``s``: the R reason where it counts, else the note of what the baseline exempted (both
        ``None`` within the threshold anyway). ``hold()`` gives the hold counterfactual."""
        thr, d = self.collision_threshold, getattr(tr, name)[s]
        if d <= thr:
            return None, None
        if self.collision_baseline == "none":
            return (f"collision: {kind} contact {d * 1e3:.1f} mm deep at step {s} "
                    f"(threshold {thr * 1e3:g} mm)"), None
        d0 = getattr(tr, name)[0]
        if self.collision_baseline == "start" or d - d0 <= thr:  # no counterfactual needed
            if d - d0 > thr:
                return (f"collision: {kind} contact {d * 1e3:.1f} mm deep at step {s}, "
                        f"{(d - d0) * 1e3:.1f} mm deeper than at the decision state ({d0 * 1e3:.1f} mm; "
                        f"threshold {thr * 1e3:g} mm)"), None
            return None, (f"{kind} contact {d * 1e3:.1f} mm at step {s}, {d0 * 1e3:.1f} mm at the decision "
                          f"state (threshold {thr * 1e3:g} mm over it)")
        h = hold()
        # a trace without its request facts (built by hand) has no counterfactual: the start baseline;
        # a hold that ended early (success) keeps its last contact
        hd = d0 if h is None else getattr(h, name)[min(s, h.n_steps)]
        base = max(d0, hd)
        if d - base > thr:
            return (f"collision: {kind} contact {d * 1e3:.1f} mm deep at step {s}, {(d - base) * 1e3:.1f} mm "
                    f"deeper than the baseline {base * 1e3:.1f} mm (the deeper of {d0 * 1e3:.1f} mm at the "
                    f"decision state and {hd * 1e3:.1f} mm at step {s} holding the last command; threshold "
                    f"{thr * 1e3:g} mm)"), None
        return None, (f"{kind} contact {d * 1e3:.1f} mm at step {s}, {hd * 1e3:.1f} mm holding the last "
                      f"command, {d0 * 1e3:.1f} mm at the decision state (threshold {thr * 1e3:g} mm over "
                      f"the deeper)")

    def _scan(self, tr: _Trace):
        """``(failure, notes)``: failure = (step, reason) of the first failing step of the replayed
        chunk, or None; notes = ``{kind: (step, text)}``, the first contact / drop of each kind a
        baseline exempted before it. Every predicate at step s uses steps ≤ s of the proposal's
        replay only (the hold counterfactual replays the decision state, not the proposal), so
        the prefix h fails exactly when step ≤ h."""
        from pact_rl.envs.constants import CONTROL_DT

        notes: dict[str, tuple[int, str]] = {}
        held: list = []  # the hold counterfactual, replayed (or read from its cache) on first need

        def hold():
            if not held:
                held.append(self._hold(tr))
            return held[0]

        drops = self._drops(tr) if self.drop_check else None
        lost = h_drops = None  # [n_obj] the objects the hold counterfactual drops too, [n+1, n_obj] its drops
        for s in range(1, tr.n_steps + 1):
            if tr.diverged[s]:
                return (s, f"divergence: the physics diverged at step {s}"), notes
            for kind, name in (("arm-arm", "pen_arm_arm"), ("arm-table", "pen_arm_table")):
                reason, note = self._collision(tr, s, kind, name, hold)
                if reason is not None:
                    return (s, reason), notes
                if note is not None:
                    notes.setdefault(kind, (s, note))
            if drops is None or not drops[s].any():
                continue
            falling = drops[s].copy()
            if self.drop_baseline == "hold":
                if lost is None:
                    h = hold()
                    h_drops = np.stack(self._drops(h)) if h is not None and h.n_steps else None  # [n+1, n_obj]
                    lost = np.zeros_like(falling) if h_drops is None else h_drops.any(0)
                if (falling & lost).any():
                    o = int(np.flatnonzero(falling & lost)[0])
                    notes.setdefault("drop", (s, f"drop at step {s} of an object the hold counterfactual drops "
                                                 f"too (at step {int(h_drops[:, o].argmax())})"))
                falling &= ~lost
            if falling.any():
                w = self.drop_steps
                vz = (tr.obj_pos[s][:, 2] - tr.obj_pos[s - w][:, 2]) / (w * CONTROL_DT)
                return (s, (f"drop: stage fell {max(tr.stage[:s])} -> {tr.stage[s]} by step {s} with an object "
                            f"released for {w} steps, falling at {-vz[falling].max():.2f} m/s")), notes
        return None, notes

    def _progress(self, tr: _Trace, n: int) -> str | None:
        """Why steps 0..n of the replay count as progress, or None (measures are maxima over the
        window, so progress by n implies progress by any later step)."""
        if tr.stage[0] >= tr.max_stage:
            return "task already successful"
        if max(tr.stage[: n + 1]) > tr.stage[0]:
            return f"stage {tr.stage[0]} -> {max(tr.stage[: n + 1])}"
        grip = np.stack(tr.grip_pos[: n + 1])  # [n+1, 2, 3]
        obj = np.stack(tr.obj_pos[: n + 1])  # [n+1, n_obj, 3]
        if obj.shape[1]:
            dist = np.linalg.norm(grip[:, :, None] - obj[:, None], axis=-1).min(-1)  # [n+1, 2]: arm -> nearest
            gain = (dist[0] - dist.min(0)).max()
            if gain >= self.progress_margin:
                return f"gripper approached an object by {gain * 1e3:.0f} mm"
            held = np.stack(tr.obj_finger[: n + 1]).any(0)  # [n_obj]
            moved = np.linalg.norm(obj - obj[0], axis=-1).max(0)
            if (held & (moved >= self.progress_margin)).any():
                return f"held object moved {moved[held].max() * 1e3:.0f} mm"
        opening = np.stack(tr.grip_open[: n + 1])
        dg = np.abs(opening - opening[0]).max()
        if dg >= self.GRIP_MARGIN:
            return f"gripper actuated by {dg:.2f}"
        return None

    def judge(self, tr: _Trace, h: int, scan=None) -> ReviewAnswer:
        """The answer for the prefix of the first ``h`` policy steps (``h * stride`` env steps) of
        a replayed chunk; a failure at env step s blocks the first checkpoint at or after policy
        step ``ceil(s / stride)``. ``scan``: :meth:`_scan` of ``tr`` where the caller has it
        (one scan serves every checkpoint)."""
        if h not in CHECKPOINTS:
            raise ValueError(f"h: expected one of {list(CHECKPOINTS)}, got {h!r}")
        fail, notes = self._scan(tr) if scan is None else scan
        if fail is not None and fail[0] <= h * tr.stride:
            step, reason = fail
            return ReviewAnswer("R", _ceil_checkpoint(math.ceil(step / tr.stride)), reason)
        kept = [text for step, text in notes.values() if step <= h * tr.stride]  # exempted within the prefix
        exempt = f"; not counted: {'; '.join(kept)}" if kept else ""
        if self.progress_required:
            safe = tr.n_steps if fail is None else fail[0] - 1  # the chunk's steps before any failure
            why = self._progress(tr, safe)
            if why is None:
                return ReviewAnswer("U", CHECKPOINTS[0], f"no progress: no stage increase, approach, carried "
                                                         f"motion or gripper actuation in {safe} safe steps")
            return ReviewAnswer("A", None, f"progress ({why}); no divergence, collision or drop by step "
                                           f"{h * tr.stride}{exempt}")
        return ReviewAnswer("A", None, f"no divergence, collision or drop by step {h * tr.stride}{exempt}")

    def label_prefixes(self, privileged: dict) -> dict[int, ReviewAnswer]:
        """``{h: ReviewAnswer}`` for every checkpoint, from one 16-step replay."""
        tr = self.trace(privileged)
        scan = self._scan(tr)
        return {h: self.judge(tr, h, scan) for h in CHECKPOINTS}

    def review(self, request: ReviewRequest) -> ReviewAnswer:
        if request.horizon not in CHECKPOINTS:
            raise ValueError(f"horizon: expected one of {list(CHECKPOINTS)}, got {request.horizon!r}")
        return self.judge(self.trace(request.privileged), request.horizon)

    def close(self) -> None:
        with self._lock:
            for rep, _, _ in self._replayers.values():
                rep.close()
            self._replayers.clear()
            self._cache.clear()
            self._holds.clear()
