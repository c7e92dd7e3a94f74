"""A scripted OpenAI-compatible chat server on 127.0.0.1 for the LLM judge's failure paths.

    with FakeChatServer([error(500), error(500), answer("#1")]) as server:
        judge = LLMJudge(server.url, ...)

The script is a list of actions used one per request, in order, the last one repeating; or a
callable `(request_body) -> action`. Actions: `answer(...)` (a chat reply), `error(status)`,
`raw(status, bytes)`, `slow(seconds, action)`, `disconnect()` (headers promise a body that never
comes). `server.requests` records every request body. `server.script` may be swapped between
requests; `server.stop_listening()` closes the port (connections are refused) until
`server.listen_again()` opens it again.
"""
from __future__ import annotations

import http.server
import json
import math
import socket
import threading
import time
from typing import Callable, Dict, List, Optional, Sequence, Union


def free_port() -> int:
    """An unused TCP port on 127.0.0.1 (nothing listens there: connections are refused)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def answer(text: str, logprobs: Optional[Dict[str, float]] = None,
           first_token: Optional[str] = None) -> dict:
    """A chat reply with content `text`; `logprobs` maps candidate tokens to their logprob at
    the first generated position (`first_token` is that position's token, by default the most
    likely candidate)."""
    choice = {"index": 0, "finish_reason": "stop",
              "message": {"role": "assistant", "content": text}}
    if logprobs is not None:
        top = [{"token": t, "logprob": lp} for t, lp in
               sorted(logprobs.items(), key=lambda kv: -kv[1])]
        token = first_token if first_token is not None else top[0]["token"]
        choice["logprobs"] = {"content": [
            {"token": token, "logprob": logprobs.get(token, -math.inf), "top_logprobs": top}]}
    return {"kind": "json", "status": 200, "body": {"object": "chat.completion",
                                                    "choices": [choice]}}


def error(status: int) -> dict:
    return {"kind": "json", "status": status, "body": {"error": {"message": "scripted"}}}


def raw(status: int, data: bytes) -> dict:
    return {"kind": "raw", "status": status, "data": data}


def slow(seconds: float, then: dict) -> dict:
    return {"kind": "slow", "seconds": seconds, "then": then}


def disconnect() -> dict:
    return {"kind": "disconnect"}


Script = Union[Sequence[dict], Callable[[dict], dict]]


class FakeChatServer:
    """Serve `script` on an ephemeral port; use as a context manager (value: the server)."""

    def __init__(self, script: Script):
        self.script = script
        self.requests: List[dict] = []
        self._lock = threading.Lock()
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # keep test output clean
                pass

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                self._act(outer._next(body))

            def _act(self, action: dict):
                kind = action["kind"]
                if kind == "slow":
                    time.sleep(action["seconds"])
                    return self._act(action["then"])
                if kind == "disconnect":
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", "4096")
                    self.end_headers()
                    self.wfile.write(b'{"choices": [')
                    self.wfile.flush()
                    self.close_connection = True
                    return None
                data = (action["data"] if kind == "raw"
                        else json.dumps(action["body"]).encode("utf-8"))
                self.send_response(action["status"])
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)
                return None

        self._handler = Handler
        self._bind(0)
        self.port = self._httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"

    def _bind(self, port: int) -> None:
        self._httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), self._handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)
        self.listening = False

    def _next(self, body: dict) -> dict:
        with self._lock:
            index = len(self.requests)
            self.requests.append(body)
        if callable(self.script):
            return self.script(body)
        return self.script[min(index, len(self.script) - 1)]

    def __enter__(self) -> "FakeChatServer":
        self._thread.start()
        self.listening = True
        return self

    def stop_listening(self) -> None:
        """Close the port: from now on connections to `url` are refused."""
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)
        self.listening = False

    def listen_again(self) -> None:
        """Serve `script` at the same `url` again."""
        self._bind(self.port)
        self.__enter__()

    def __exit__(self, *exc) -> None:
        if self.listening:
            self.stop_listening()
