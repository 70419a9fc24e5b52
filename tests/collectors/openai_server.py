"""A scripted OpenAI-compatible chat-completions server for tests (127.0.0.1, port 0).

Reusable by any test that needs a VLM reviewer endpoint::

    from tests.collectors.openai_server import OpenAIServer, Reply, answer

    def script(body, index):                 # body: the parsed JSON request; index: 0, 1, 2, ...
        h = request_horizon(body)
        return answer("approve") if h <= 8 else Reply(status=503)

    with OpenAIServer(script, api_key="sk-test") as server:
        reviewer = VLMReviewer(server.base_url, "test-model", api_key_env=..., timeout_s=1)
        ...
        server.count, server.requests[0].body, server.requests[0].headers

The script returns a :class:`Reply` (or a ``str``: the assistant content, or a ``dict``: a JSON
answer object to serialize as the content). A reply can be delayed, be an HTTP error, reset the
connection, hang until the client goes away (``server.disconnects`` counts the clients that
closed a hanging request), or send an arbitrary (malformed) body. A client that goes away before
its request is complete (a body shorter than its ``Content-Length``: a cancellation that fell
between the client's header and body sends) counts as a disconnect, not as a request: the script
never sees it, as a real server never would. Requests to any path other than
``/v1/chat/completions``, or without the expected ``Authorization: Bearer <api_key>`` when one is
set, get 404 / 401 without calling the script. Every request is recorded (thread-safe).

``shape`` makes the server check the request's generation fields as real servers do, answering
HTTP 400 with an OpenAI-style error body (``{"error": {"message", "type", "param", "code"}}``)
without calling the script:

* ``"reasoning"`` — OpenAI's reasoning models (GPT-5, o-series): ``max_tokens`` is rejected (use
  ``max_completion_tokens``), and so is any ``temperature`` other than the default 1;
* ``"legacy"`` — a server that predates ``max_completion_tokens`` and forbids unknown fields: it
  is rejected (use ``max_tokens``).
"""

from __future__ import annotations

import json
import re
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

__all__ = ["OpenAIServer", "RecordedRequest", "Reply", "SHAPES", "answer", "completion_body", "request_horizon",
           "request_images", "request_text", "shape_error"]

SHAPES = (None, "reasoning", "legacy")


@dataclass
class Reply:
    """What the server does with one request.

    ``content``: the assistant message content of a normal chat completion (status 200).
    ``status``: HTTP status (an error status sends ``body`` or a JSON error object).
    ``body``: raw bytes sent instead of a completion (e.g. malformed JSON).
    ``delay_s``: sleep before answering (longer than the client timeout → a client timeout).
    ``reset``: read the request, then close the connection with a TCP RST and send nothing.
    ``hang``: never answer; wait until the client closes the connection (counted in
    ``OpenAIServer.disconnects``) or the server closes.
    """

    content: str | None = None
    status: int = 200
    body: bytes | None = None
    delay_s: float = 0.0
    reset: bool = False
    hang: bool = False
    headers: dict[str, str] = field(default_factory=dict)


@dataclass
class RecordedRequest:
    index: int
    path: str
    headers: dict[str, str]
    body: dict | None  # None if the body was not JSON
    received_at: float


def answer(status: str, blocked: int | None = None, reason: str = "scripted") -> str:
    """The JSON answer content the reviewer schema expects (status: approve/reject/unknown)."""
    return json.dumps({"status": status, "blocked_checkpoint": blocked, "reason": reason})


def completion_body(content: str, model: str = "test-model") -> bytes:
    return json.dumps({
        "id": "chatcmpl-test", "object": "chat.completion", "created": int(time.time()), "model": model,
        "choices": [{"index": 0, "finish_reason": "stop",
                     "message": {"role": "assistant", "content": content}}],
        "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2},
    }).encode()


def request_text(body: dict) -> str:
    """All text parts of all messages of a chat request, joined by newlines."""
    out = []
    for m in body.get("messages", []):
        c = m.get("content")
        if isinstance(c, str):
            out.append(c)
        elif isinstance(c, list):
            out.extend(p.get("text", "") for p in c if p.get("type") == "text")
    return "\n".join(out)


def request_images(body: dict) -> list[str]:
    """The image URLs (data URLs) of a chat request, in order."""
    return [p["image_url"]["url"] for m in body.get("messages", []) if isinstance(m.get("content"), list)
            for p in m["content"] if p.get("type") == "image_url"]


_H = re.compile(r"first h = (\d+) steps")


def request_horizon(body: dict) -> int | None:
    """The horizon h that a :class:`VLMReviewer` request reviews (parsed from its prompt)."""
    m = _H.search(request_text(body))
    return int(m.group(1)) if m else None


def _error(message: str, param: str, code: str) -> dict:
    return {"error": {"message": message, "type": "invalid_request_error", "param": param, "code": code}}


def shape_error(body, shape: str | None) -> dict | None:
    """The HTTP 400 error object a server of ``shape`` answers to request ``body``, or None."""
    if shape is None or not isinstance(body, dict):
        return None
    if shape == "reasoning":
        if "max_tokens" in body:
            return _error("Unsupported parameter: 'max_tokens' is not supported with this model. "
                          "Use 'max_completion_tokens' instead.", "max_tokens", "unsupported_parameter")
        if body.get("temperature", 1) != 1:
            return _error(f"Unsupported value: 'temperature' does not support {body['temperature']} with this "
                          "model. Only the default (1) value is supported.", "temperature", "unsupported_value")
        return None
    if shape == "legacy":
        if "max_completion_tokens" in body:
            return _error("max_completion_tokens: Extra inputs are not permitted", "max_completion_tokens",
                          "extra_forbidden")
        return None
    raise ValueError(f"shape: expected one of {list(SHAPES)}, got {shape!r}")


class OpenAIServer:
    """The scripted server; ``base_url`` is ``http://127.0.0.1:<port>/v1``. Use as a context manager
    (or call :meth:`close`). ``script(body, index) -> Reply | str | dict``."""

    def __init__(self, script: Callable[[dict, int], Reply | str | dict], *, api_key: str | None = None,
                 model: str = "test-model", shape: str | None = None):
        if shape not in SHAPES:
            raise ValueError(f"shape: expected one of {list(SHAPES)}, got {shape!r}")
        self.script = script
        self.api_key = api_key
        self.model = model
        self.shape = shape
        self.requests: list[RecordedRequest] = []
        self._lock = threading.Lock()
        self._count = 0
        self._disconnects = 0
        self._closing = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def _send(self, status: int, body: bytes, headers=None):
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Connection", "close")
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(body)
                self.close_connection = True

            def do_POST(self):
                n = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(n)
                if len(raw) < n:  # the client went away mid-request (aborted between its header and
                    with server._lock:  # body sends): no request reached the server, none is counted
                        server._disconnects += 1
                    self.close_connection = True
                    return
                try:
                    body = json.loads(raw)
                except (json.JSONDecodeError, UnicodeDecodeError):
                    body = None
                with server._lock:
                    index = server._count
                    server._count += 1
                    server.requests.append(RecordedRequest(index, self.path, dict(self.headers.items()), body,
                                                           time.monotonic()))
                if self.path.rstrip("/") != "/v1/chat/completions":
                    return self._send(404, b'{"error": {"message": "not found"}}')
                if server.api_key is not None and self.headers.get("Authorization") != f"Bearer {server.api_key}":
                    return self._send(401, b'{"error": {"message": "invalid api key"}}')
                error = shape_error(body, server.shape)
                if error is not None:
                    return self._send(400, json.dumps(error).encode())
                reply = server.script(body, index)
                if isinstance(reply, dict):
                    reply = Reply(content=json.dumps(reply))
                elif isinstance(reply, str):
                    reply = Reply(content=reply)
                if reply.delay_s:
                    time.sleep(reply.delay_s)
                if reply.hang:
                    return self._hang()
                if reply.reset:
                    self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    self.connection.close()
                    self.close_connection = True
                    return
                if reply.body is not None:
                    data = reply.body
                elif reply.status >= 400:
                    data = json.dumps({"error": {"message": f"scripted HTTP {reply.status}"}}).encode()
                else:
                    data = completion_body(reply.content or "", server.model)
                try:
                    self._send(reply.status, data, reply.headers)
                except OSError:  # the client gave up (timed out) meanwhile
                    self.close_connection = True

            def _hang(self):
                """Answer nothing until the client closes the connection or the server closes."""
                self.close_connection = True
                while not server._closing.is_set():
                    readable, _, _ = select.select([self.connection], [], [], 0.02)
                    if not readable:
                        continue
                    try:  # the request was read in full: readable now means the client left
                        gone = self.connection.recv(1, socket.MSG_PEEK) == b""
                    except OSError:
                        gone = True
                    if gone:
                        with server._lock:
                            server._disconnects += 1
                        return

            def finish(self):
                try:
                    super().finish()
                except OSError:
                    pass

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            request_queue_size = 128

            def handle_error(self, request, client_address):  # a reset or a gone client: not news
                pass

        self._httpd = Server(("127.0.0.1", 0), Handler)
        self.port = self._httpd.server_address[1]
        self.base_url = f"http://127.0.0.1:{self.port}/v1"
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs=dict(poll_interval=0.05),
                                        daemon=True)
        self._thread.start()

    @property
    def count(self) -> int:
        with self._lock:
            return self._count

    @property
    def disconnects(self) -> int:
        """Clients that closed the connection of a hanging request (``Reply(hang=True)``) or went
        away before their request was complete (those are not in :attr:`count`)."""
        with self._lock:
            return self._disconnects

    def close(self) -> None:
        self._closing.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> "OpenAIServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
