"""From a user's sentence to the thing to look for ("Where is my red backpack?" -> "red backpack").

The paper asks an LLM; we ship a rule-based extractor that needs nothing, and optionally call
any OpenAI-compatible chat endpoint (a local llama.cpp or Ollama server) with a timeout.
"""

from __future__ import annotations

import json
import re
import urllib.error
import urllib.request
from typing import Any

from epg.errors import EpgError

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


def extract_query_llm(sentence: str, url: str, model: str = "default", timeout_s: float = 10.0,
                      api_key: str | None = None) -> str:
    """The searched phrase according to an OpenAI-compatible chat-completions endpoint.

    `url` is the server's base (e.g. `http://127.0.0.1:8080/v1`) or the full
    `.../chat/completions` address. Unreachable or malformed answers raise EpgError.
    """
    endpoint = url.rstrip("/")
    if not endpoint.endswith("/chat/completions"):
        endpoint += "/chat/completions"
    body = {"model": model, "temperature": 0, "max_tokens": 32,
            "messages": [{"role": "system", "content": LLM_SYSTEM_PROMPT},
                         {"role": "user", "content": sentence}]}
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    request = urllib.request.Request(endpoint, data=json.dumps(body).encode(), headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as response:
            answer: Any = json.loads(response.read())
    except urllib.error.HTTPError as exc:
        raise EpgError(f"LLM endpoint {endpoint} answered HTTP {exc.code}") from None
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise EpgError(f"LLM endpoint {endpoint} is unreachable ({reason})") from None
    except json.JSONDecodeError:
        raise EpgError(f"LLM endpoint {endpoint} did not answer JSON") from None
    try:
        content = answer["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise EpgError(f"LLM endpoint {endpoint} gave no chat completion") from None
    phrase = str(content).strip().strip(" \"'.?!").splitlines()
    if not phrase or not phrase[0].strip():
        raise EpgError(f"LLM endpoint {endpoint} gave an empty answer")
    return phrase[0].strip()


def query_from_sentence(sentence: str, llm_url: str | None = None, **llm_options: Any) -> str:
    """The LLM's extraction when an endpoint is given, else the rule-based one."""
    if llm_url:
        return extract_query_llm(sentence, llm_url, **llm_options)
    return extract_query(sentence)
