"""The LLM judge's plumbing: one chat-completions POST with its failure kinds, and the answer
cache on disk. Standard library only.

    url = chat_url("http://127.0.0.1:8000")          # -> .../v1/chat/completions
    reply = post_json(url, body, timeout_s=30.0)      # raises JudgeRequestError(kind)
    cache = JudgeCache("answers.jsonl"); cache.put(key, probs); cache.get(key)

Failure kinds (the `error_<kind>` counters of the judge's stats): connection, timeout,
disconnect, http_5xx, http_429, http_4xx, bad_json; `RETRYABLE` are worth another try.
"""
from __future__ import annotations

import http.client
import json
import os
import socket
import threading
import urllib.error
import urllib.request
from typing import Dict, List, Optional

import numpy as np


class JudgeCache:
    """Answers by key, kept in memory and appended to a JSON-lines file (None: memory only).
    Thread-safe. A corrupt line (e.g. a run killed mid-write) is skipped on load."""

    def __init__(self, path: Optional[str] = None):
        self.path = path
        self._lock = threading.Lock()
        self._data: Dict[str, List[float]] = {}
        if path and os.path.exists(path):
            with open(path, encoding="utf-8") as fh:
                for line in fh:
                    try:
                        row = json.loads(line)
                        self._data[row["key"]] = [float(x) for x in row["answer"]]
                    except (ValueError, KeyError, TypeError):
                        continue

    def __len__(self) -> int:
        return len(self._data)

    def get(self, key: str) -> Optional[np.ndarray]:
        with self._lock:
            value = self._data.get(key)
        return None if value is None else np.asarray(value)

    def put(self, key: str, answer: np.ndarray) -> None:
        row = [float(x) for x in answer]
        with self._lock:
            self._data[key] = row
            if self.path:
                os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
                with open(self.path, "a", encoding="utf-8") as fh:
                    fh.write(json.dumps({"key": key, "answer": row}) + "\n")


class JudgeRequestError(Exception):
    """A failed chat request; `kind` is the stats counter it lands in."""

    def __init__(self, kind: str, detail: str = ""):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


RETRYABLE = ("connection", "timeout", "disconnect", "http_5xx", "http_429", "bad_json")


def chat_url(url: str) -> str:
    """The chat-completions endpoint for a base URL (`http://host:port`, `.../v1`, or the full
    endpoint)."""
    url = url.rstrip("/")
    if url.endswith("/chat/completions"):
        return url
    if url.endswith("/v1"):
        return url + "/chat/completions"
    return url + "/v1/chat/completions"


def post_json(url: str, body: dict, timeout_s: float) -> dict:
    """POST `body` as JSON, return the decoded reply; raise JudgeRequestError by failure kind."""
    request = urllib.request.Request(
        url, data=json.dumps(body).encode("utf-8"),
        headers={"Content-Type": "application/json"}, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as reply:
            raw = reply.read()
    except urllib.error.HTTPError as e:
        kind = "http_429" if e.code == 429 else ("http_5xx" if e.code >= 500 else "http_4xx")
        raise JudgeRequestError(kind, f"HTTP {e.code}") from None
    except (http.client.IncompleteRead, http.client.RemoteDisconnected,
            ConnectionResetError, BrokenPipeError) as e:
        raise JudgeRequestError("disconnect", repr(e)) from None
    except (socket.timeout, TimeoutError) as e:
        raise JudgeRequestError("timeout", repr(e)) from None
    except urllib.error.URLError as e:
        if isinstance(e.reason, (socket.timeout, TimeoutError)):
            raise JudgeRequestError("timeout", repr(e.reason)) from None
        raise JudgeRequestError("connection", repr(e.reason)) from None
    except (http.client.HTTPException, OSError) as e:
        raise JudgeRequestError("connection", repr(e)) from None
    try:
        return json.loads(raw)
    except ValueError:
        raise JudgeRequestError("bad_json", raw[:80].decode("utf-8", "replace")) from None


def completions_url(url: str) -> str:
    """The (plain text) completions endpoint for a base URL (`http://host:port`, `.../v1`, the
    full endpoint, or a chat-completions endpoint)."""
    url = url.rstrip("/")
    if url.endswith("/chat/completions"):
        url = url[: -len("/chat/completions")]
    if url.endswith("/completions"):
        return url
    if url.endswith("/v1"):
        return url + "/completions"
    return url + "/v1/completions"
