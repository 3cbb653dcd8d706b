"""From a user's sentence to the thing to look for ("Where is my red backpack?" -> "red backpack").

The paper asks an LLM; we ship a rule-based extractor that needs nothing, and optionally call
any OpenAI-compatible chat endpoint (a local llama.cpp or Ollama server): one deadline for the
whole request, a cap on the bytes read, and on any failure of the endpoint the rule-based
extractor (after a one-line warning).
"""

from __future__ import annotations

import http.client
import json
import re
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from typing import Any

from epg.errors import EpgError
from epg.io import checks
from epg.io.text import printable

LLM_SYSTEM_PROMPT = (
    "You help a robot search its map. From the user's message, extract only the object, place "
    "or notion the user wants to find, as a short noun phrase without articles or possessives. "
    "Answer with that phrase only, no punctuation, no explanation.")

_LEADS = [
    r"(?:can|could|would) you (?:please )?(?:tell me |show me )?",
    r"please ",
    r"(?:hey|ok|okay) (?:robot)?,? ",
    r"i(?: am|'m) (?:looking|searching) for ",
    r"i (?:need|want) to find ",
    r"i (?:need|want) ",
    r"where (?:is|are|was|were|'s) ",
    r"where(?:'s| is) ",
    r"where (?:can|could|do|did|would|should) (?:i|we|you) (?:find|get|see|put|leave|sit|go for) ",
    r"where (?:did|have) (?:i|we) (?:leave|left|put|see|seen) ",
    r"is there (?:any )?",
    r"are there (?:any )?",
    r"do (?:we|you|i) have ",
    r"(?:find|locate|show|search for|look for|get) (?:me )?",
    r"(?:take|bring|lead|guide|navigate) (?:me |us )?(?:to|towards) ",
    r"(?:go|drive|walk|move|head) (?:to|towards) ",
]
_ARTICLES = r"(?:the|a|an|my|our|your|some|any|this|that|these|those|his|her|their)\s+"
_TRAILERS = r"(?:\s+(?:please|for me|in (?:the|this) (?:house|room|map|place)|around here|here|now))+$"


def extract_query(sentence: str) -> str:
    """The searched phrase of `sentence`, by rules; the sentence itself when no rule applies."""
    text = " ".join(sentence.strip().split())
    text = re.sub(r"[?!.,;:]+$", "", text).strip()
    lowered = text.lower()
    changed = True
    while changed:
        changed = False
        for lead in _LEADS:
            match = re.match(lead, lowered)
            if match and match.end() < len(lowered):
                lowered = lowered[match.end():]
                changed = True
    lowered = re.sub(_TRAILERS, "", lowered)
    lowered = re.sub(r"^" + _ARTICLES, "", lowered)
    lowered = re.sub(r"\s+(?:is|are) (?:located|kept)$", "", lowered)
    return lowered.strip(" ?!.,;:'\"") or sentence.strip()


MAX_REPLY_BYTES = 1 << 20
"""Bytes read from the endpoint at most (a chat completion of a short phrase is < 2 kB)."""
MAX_PHRASE_CHARS = 200


class LlmError(EpgError):
    """The LLM endpoint failed: unreachable, too slow, or an unusable answer."""


def _read_reply(endpoint: str, data: bytes, headers: dict[str, str], deadline: float,
                max_bytes: int, connection: list[http.client.HTTPConnection]) -> tuple[int, bytes]:
    """POST `data`, read the reply body under one deadline and a byte cap; (status, body)."""
    parts = urllib.parse.urlsplit(endpoint)
    kind = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
    remaining = max(0.001, deadline - time.monotonic())
    conn = kind(parts.hostname or "", parts.port, timeout=remaining)
    connection.append(conn)
    target = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    conn.request("POST", target, body=data, headers=headers)
    response = conn.getresponse()
    length = response.getheader("Content-Length")
    if length is not None and length.isdigit() and int(length) > max_bytes:
        raise LlmError(f"answer of {int(length)} bytes is larger than the {max_bytes} bytes allowed")
    body = bytearray()
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("deadline passed")
        if conn.sock is not None:
            conn.sock.settimeout(remaining)
        chunk = response.read1(65536)
        if not chunk:
            break
        body += chunk
        if len(body) > max_bytes:
            raise LlmError(f"answer is larger than the {max_bytes} bytes allowed")
    return response.status, bytes(body)


def post_json(endpoint: str, payload: Any, timeout_s: float, max_bytes: int = MAX_REPLY_BYTES,
              headers: dict[str, str] | None = None) -> Any:
    """POST `payload` as JSON and return the parsed JSON answer. `timeout_s` bounds the whole
    request (connect, send, headers and body), `max_bytes` the body; every failure is LlmError."""
    deadline = time.monotonic() + timeout_s
    outcome: dict[str, Any] = {}
    connection: list[http.client.HTTPConnection] = []
    data = json.dumps(payload).encode()
    sent = {"Content-Type": "application/json", **(headers or {})}

    def work() -> None:
        try:
            outcome["reply"] = _read_reply(endpoint, data, sent, deadline, max_bytes, connection)
        except BaseException as exc:  # handed to the caller's thread
            outcome["error"] = exc

    thread = threading.Thread(target=work, name="epg-llm", daemon=True)
    thread.start()
    thread.join(timeout_s + 0.5)
    if thread.is_alive():
        for conn in connection:
            conn.close()
        raise LlmError(f"LLM endpoint {endpoint} gave no complete answer within {timeout_s:g} s")
    error = outcome.get("error")
    if isinstance(error, LlmError):
        raise LlmError(f"LLM endpoint {endpoint}: {error}") from None
    if isinstance(error, (TimeoutError, socket.timeout)):
        raise LlmError(f"LLM endpoint {endpoint} gave no complete answer within {timeout_s:g} s") from None
    if isinstance(error, (OSError, http.client.HTTPException, ValueError, UnicodeError)):
        reason = getattr(error, "strerror", None) or type(error).__name__
        detail = str(error).splitlines()[0][:120] if str(error) else ""
        raise LlmError(f"LLM endpoint {endpoint} is unreachable or did not answer HTTP "
                       f"({reason}{': ' + detail if detail and detail != reason else ''})") from None
    if error is not None:
        raise error
    status, body = outcome["reply"]
    if status != 200:
        raise LlmError(f"LLM endpoint {endpoint} answered HTTP {status}")
    try:
        return json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise LlmError(f"LLM endpoint {endpoint} did not answer JSON") from None


def extract_query_llm(sentence: str, url: str, model: str = "default", timeout_s: float = 10.0,
                      api_key: str | None = None, max_bytes: int = MAX_REPLY_BYTES) -> str:
    """The searched phrase according to an OpenAI-compatible chat-completions endpoint.

    `url` is the server's base (e.g. `http://127.0.0.1:8080/v1`) or the full
    `.../chat/completions` address. The request has one deadline (`timeout_s`) and reads at
    most `max_bytes`; the phrase is its first line without control characters. Any failure
    raises LlmError (one line).
    """
    timeout_s = checks.positive("timeout_s", timeout_s, 3600.0)
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise LlmError(f"LLM endpoint must be an http:// or https:// URL, got '{printable(url)}'")
    endpoint = url.rstrip("/")
    if not endpoint.endswith("/chat/completions"):
        endpoint += "/chat/completions"
    body = {"model": model, "temperature": 0, "max_tokens": 32,
            "messages": [{"role": "system", "content": LLM_SYSTEM_PROMPT},
                         {"role": "user", "content": sentence}]}
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    answer = post_json(endpoint, body, timeout_s, max_bytes, headers)
    try:
        content = answer["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise LlmError(f"LLM endpoint {endpoint} gave no chat completion") from None
    if not isinstance(content, str):
        raise LlmError(f"LLM endpoint {endpoint} gave no text answer")
    lines = [printable(line).strip().strip(" \"'.?!") for line in content.strip().splitlines()]
    phrase = next((line for line in lines if line), "")
    if not phrase:
        raise LlmError(f"LLM endpoint {endpoint} gave an empty answer")
    return phrase[:MAX_PHRASE_CHARS]


def query_from_sentence(sentence: str, llm_url: str | None = None,
                        warn: Callable[[str], None] | None = None, **llm_options: Any) -> str:
    """The LLM's extraction when an endpoint is given, else the rule-based one.

    One rule for every endpoint failure: with `warn`, it is told the reason in one line and
    the rule-based extractor answers; without `warn`, the LlmError is raised."""
    if llm_url:
        try:
            return extract_query_llm(sentence, llm_url, **llm_options)
        except LlmError as exc:
            if warn is None:
                raise
            warn(f"{exc}; using the rule-based extractor")
    return extract_query(sentence)
