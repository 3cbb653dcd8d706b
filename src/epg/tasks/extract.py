"""From a user's sentence to the thing to look for ("Where is my red backpack?" -> "red backpack").

The paper asks an LLM; we ship a rule-based extractor that needs nothing, and optionally call
any OpenAI-compatible chat endpoint (a local llama.cpp or Ollama server): one deadline for the
whole request, a cap on the bytes read, and on any failure of the endpoint the rule-based
extractor (after a one-line warning).
"""

from __future__ import annotations

import json
import re
import threading
import time
import unicodedata
import urllib.parse
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from epg import checks
from epg.errors import EpgError
from epg.io.text import printable

if TYPE_CHECKING:
    import http.client

LLM_SYSTEM_PROMPT = (
    "You help a robot search its map. From the user's message, extract only the object, place "
    "or notion the user wants to find, as a short noun phrase without articles or possessives. "
    "Answer with that phrase only, no punctuation, no explanation.")

_FIND_VERBS = re.compile(r"^(?:find|get|see|buy|grab|borrow|fetch|locate|obtain|pick up|look for|"
                         r"search for|spot) (?P<x>.+)$")
"""Verbs of "where can I VERB X" / "I need to VERB X" that look for X itself; any other verb
names an activity, and the searched phrase is a place for it ("where can I read" -> "place to read")."""

NEEDS = {"hungry": "food", "starving": "food", "thirsty": "drink", "tired": "bed", "sleepy": "bed"}
"""What a user who states a need ("I'm hungry") is looking for."""

ACTIVITY_OBJECTS = {"sit": "chair", "sleep": "bed", "lie down": "bed"}
"""Activities with one usual object, searched as that object: ConSE, the offline semantic
encoder, knows objects (ImageNet classes), not places. On RedKitchen (36 nodes, every one of
the top 6 views for either phrase shows a chair) "chair" is found (relevance 0.50, threshold
0.50) and "place to sit" is not (0.35); the activity's own words stay for the rest ("place to
wash hands" 0.31 against "sink" 0.15, "place to cook" 0.44 against "stove" 0.27)."""

_CONTRACTIONS = [(r"\bwhere's\b", "where is"), (r"\bwhere're\b", "where are"), (r"\bi'm\b", "i am"),
                 (r"\bwe're\b", "we are"), (r"\bwhat's\b", "what is"), (r"\bthere's\b", "there is"),
                 (r"\bi'd\b", "i would"), (r"\bwe'd\b", "we would"), (r"\blet's\b", "let us")]
_POLITE = re.compile(r"^(?:(?:hey|hi|hello|ok|okay|excuse me|robot)(?: robot)?,? |please,? |let us |"
                     r"(?:can|could|would|will) you (?:please )?)(?P<x>.+)$")
_TRAILERS = re.compile(r"(?:,?\s+(?:please|for me|if you can|in (?:the|this|our|my) (?:house|home|"
                       r"flat|apartment|building|room|map|place)|around here|near here|nearby|here|"
                       r"anywhere|right now|now))+$")
_ARTICLES = re.compile(r"^(?:(?:the|a|an|my|our|your|some|any|this|that|these|those|his|her|their|"
                       r"nearest|closest)\s+)+")
_WORD_ARTICLES = re.compile(r"\b(?:the|a|an|my|our|your|his|her|their|some)\s+")
_STATE = re.compile(r"(?:\s+(?:is|are|was|were))?(?:\s+(?:usually|normally))?"
                    r"(?:\s+(?:kept|stored|located))?$")
_WHO = r"(?:i|we|one|you|people)"
_PLACE = r"(?:somewhere|anywhere|someplace|some place|any place|a place|a spot|place|spot)"


def _same(x: str) -> str:
    return x


def _activity(x: str) -> str:
    """"wash my hands" -> "wash hands", "sit down" -> "sit": what a place is for."""
    x = re.sub(r"\s+for a (?:bit|while|moment|minute)$", "", x)
    x = _WORD_ARTICLES.sub("", x)
    return re.sub(r"^sit down\b", "sit", x)


def _place(x: str) -> str:
    """What to search for a place to do `x`: its usual object, else "place to ACTIVITY"."""
    activity = _activity(x)
    return ACTIVITY_OBJECTS.get(activity, "place to " + activity)


def _place_for(x: str) -> str:
    """"where can I VERB ...": the object of a finding verb, else a place for the activity."""
    found = _FIND_VERBS.match(x)
    return found["x"] if found else _place(x)


_RULES: list[tuple[re.Pattern[str], Callable[[str], str]]] = [(re.compile(p), f) for p, f in [
    (r"^(?:tell|show) (?:me |us )?where (?P<x>.+)$", _same),
    (r"^do you know where (?P<x>.+)$", _same),
    (rf"^where (?:do|does) {_WHO} (?:keep|store|hang) (?P<x>.+)$", _same),
    (rf"^where (?:did|have|had) {_WHO} (?:last )?(?:leave|left|put|see|seen|drop|dropped) (?P<x>.+)$",
     _same),
    (r"^(?:i|we) (?:left|put|dropped|saw) (?P<x>.+)$", _same),
    (rf"^where (?:can|could|do|would|should|might|may|shall) {_WHO} (?P<x>.+)$", _place_for),
    (r"^(?:can|could|may) (?:i|we) (?P<x>.+?)(?: somewhere)?$", _place_for),
    (r"^where (?:is|are|was|were) (?P<x>.+)$", _same),
    (r"^(?:is|are) there (?P<x>.+)$", _same),
    (r"^(?:how (?:do|can|could|would|should) (?:i|we) (?:get|go|reach)(?: to)?|"
     r"what is the (?:way|route|path) to|which way (?:is|to)) (?P<x>.+)$", _same),
    (r"^(?:in )?which room (?:has|holds|contains|is|are) (?P<x>.+?)(?: in)?$", _same),
    (r"^have you (?:seen|found|spotted) (?P<x>.+)$", _same),
    (r"^(?:do|did) (?:we|you|i) (?:have|own|keep) (?P<x>.+)$", _same),
    (r"^(?:i|we) (?:am|are) (?:looking|searching) for (?P<x>.+)$", _same),
    (r"^(?:i|we) (?:need|want|would like|would love) to (?P<x>.+)$", _place_for),
    (r"^(?:i|we) (?:need|want|would like) (?P<x>.+)$", _same),
    (r"^(?:take|bring|lead|guide|drive|walk|navigate|get|show) (?:me |us )?(?:the way )?"
     r"(?:to|towards|into|over to|back to) (?P<x>.+)$", _same),
    (rf"^(?:take|bring|lead|guide|drive) (?:me|us) (?P<x>{_PLACE} .+)$", _same),
    (r"^(?:go|drive|walk|move|head|navigate|return) (?:to|towards|into|over to|back to) (?P<x>.+)$",
     _same),
    (r"^(?:find|locate|show|search for|look for|get|fetch|bring|point me to) (?:me |us )?(?P<x>.+)$",
     _same),
    (rf"^{_PLACE}(?: where)? (?:i|we) (?:can|could|might) (?P<x>.+)$", _place),
    (rf"^{_PLACE} to (?P<x>.+)$", _place),
    (r"^(?:somewhere|someplace|anywhere) (?P<x>[a-z]+)$", lambda x: x + " place"),
]]
MAX_REWRITES = 6
"""Rules applied one after the other at most ("could you tell me where I left my keys")."""


def extract_query(sentence: str) -> str:
    """The searched phrase of `sentence`, by rules; the sentence itself when no rule applies.

    Questions become the thing they ask for ("Where did I leave my phone?" -> "phone"); an
    activity becomes its usual object (`ACTIVITY_OBJECTS`: "Where can I sit down?" -> "chair"),
    else a place for it in the user's words ("Where can I wash my hands?" -> "place to wash
    hands"); a stated need becomes what meets it (`NEEDS`: "I'm hungry" -> "food"). The
    phrasings covered are listed in tests/test_extract.py."""
    text = " ".join(sentence.replace("\u2019", "'").lower().split())
    text = text.strip(" ?!.,;:'\"\u00bf\u00a1\uff1f\u3002")
    for pattern, full in _CONTRACTIONS:
        text = re.sub(pattern, full, text)
    need = re.fullmatch(r"(?:i|we) (?:am|are|feel|get|getting)(?: (?:so|very|really|a bit|"
                        r"quite|feeling|getting))* (?P<x>[a-z]+)", text)
    if need and need["x"] in NEEDS:
        return NEEDS[need["x"]]
    for _ in range(MAX_REWRITES):
        text = _TRAILERS.sub("", text)
        rule = _POLITE.match(text)
        if rule is None:
            rule, rewrite = next(((m, f) for p, f in _RULES if (m := p.match(text))), (None, _same))
        else:
            rewrite = _same
        if rule is None:
            break
        text = rewrite(rule["x"].strip())
    text = _STATE.sub("", _TRAILERS.sub("", text))
    text = _ARTICLES.sub("", text)
    if text.startswith("place to "):
        text = _place(text[len("place to "):])
    return text.strip(" ?!.,;:'\"") or sentence.strip()


ENGLISH_ONLY = "the semantic encoder reads English only"

FOREIGN_WORDS = {
    "German": "wo ist der das und ich nicht mein meine meinen meinem bitte gibt ein eine einen wie "
              "wir sind zum zur auf mit habe hast wohin welche welcher welches finde kann mir mich "
              "dem es",
    "French": "où est le les je mon ma mes une des sont suis trouve trouver puis peux avez vous nous "
              "dans avec pour du au aux ce cette qui que quoi il elle plaît voudrais cherche la de et "
              "en",
    "Spanish": "dónde donde está esta están estan el los las una mis por qué cómo cuál puedo "
               "encuentro encontrar busco tengo quiero necesito del con la de en es",
    "Italian": "dov è il lo gli la sono mio mia miei trovo posso della delle dei un una sta",
    "Portuguese": "onde está meu minha você não fica em uma um de",
    "Dutch": "waar ik mijn het een niet ligt staat vinden zijn de",
}
"""Common words of questions in other languages that are not English words, or rare in English
questions ("die", "was", "bin", "hay", "um", "im", "dove", "per", "mi" and "van" are left out)."""
_FOREIGN_SETS = {language: frozenset(listed.split()) for language, listed in FOREIGN_WORDS.items()}
_FOREIGN = frozenset().union(*_FOREIGN_SETS.values())
ENGLISH_WORDS = ("where what which how is are was were the a an my our your i me we you can could "
                 "would should do does did have has there to of in on at for with and or it this that "
                 "these those some any find show take go get need want please here")
"""English function words: the weight against a foreign word in an English question."""
_ENGLISH = frozenset(ENGLISH_WORDS.split())
_NON_LATIN_NAMES = {"CJK": "Chinese or Japanese", "HIRAGANA": "Japanese", "KATAKANA": "Japanese",
                    "HANGUL": "Korean"}


def _script(letter: str) -> str:
    """The script of a letter as Unicode names it ("LATIN", "CYRILLIC", "CJK", ...)."""
    return unicodedata.name(letter, "UNKNOWN").split()[0]


def unreadable_reason(text: str) -> str | None:
    """Why the semantic encoder cannot read `text`, in one line, or None when it can.

    The shipped semantic encoders (CLIP, ConSE) read English only. `text` is not English when
    a word is written without a Latin letter (Cyrillic, Chinese, Arabic...), or when words
    common in German, French, Spanish, Italian, Portuguese or Dutch questions (`FOREIGN_WORDS`,
    and "¿", "¡") outnumber English function words and are at least two or half of the words.
    A single foreign noun ("Küche") cannot be told from English and is searched."""
    words = re.findall(r"[^\W\d_]+", text.lower())
    for word in words:
        scripts = {_script(c) for c in word}
        if "LATIN" not in scripts:
            name = next(iter(sorted(scripts)))
            script = _NON_LATIN_NAMES.get(name, name.capitalize())
            return f"it is written in {script} letters and {ENGLISH_ONLY}"
    foreign = [w for w in words if w in _FOREIGN] + [c for c in text if c in "\u00bf\u00a1"]
    english = sum(w in _ENGLISH for w in words)
    if foreign and len(foreign) > english and (len(foreign) >= 2 or 2 * len(foreign) >= len(words)):
        named = ", ".join(f'"{w}"' for w in dict.fromkeys(foreign))
        language = max(_FOREIGN_SETS, key=lambda name: sum(w in _FOREIGN_SETS[name] for w in foreign))
        return f"it looks {language}, not English ({named}), and {ENGLISH_ONLY}"
    return None


def unreadable_message(query: str, reason: str) -> str:
    """The "not found" line of a text the encoder cannot read (`unreadable_reason`)."""
    return f'I cannot look for "{query}": {reason}'


MAX_REPLY_BYTES = 1 << 20
"""Bytes read from the endpoint at most (a chat completion of a short phrase is < 2 kB)."""
MAX_PHRASE_CHARS = 200


class LlmError(EpgError):
    """The LLM endpoint failed: unreachable, too slow, or an unusable answer."""


def _read_reply(endpoint: str, data: bytes, headers: dict[str, str], deadline: float,
                max_bytes: int, connection: list[http.client.HTTPConnection]) -> tuple[int, bytes]:
    """POST `data`, read the reply body under one deadline and a byte cap; (status, body)."""
    import http.client  # here, not at the top: it brings ssl, 60 ms of every cold query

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
    import http.client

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
    if isinstance(error, TimeoutError):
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
