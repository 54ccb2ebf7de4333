"""LLM quantisation of new contexts (SN26_SPEC §D.2) over any OpenAI-compatible chat-completions endpoint.

Stdlib only (the runtime path has no HTTP client package). One query per variable per context, the paper's
prompt followed by ``"\\n\\nThe task is: " + context``, temperature 0, and only a bare integer 0–100 is accepted
(the legacy digit-scraping parser turned "7 out of 10" into 710). Values produced here are *not* the
training quantisation of the published model; `LLMQuantiser.label` names the model so every score can say so.
"""

from __future__ import annotations

import http.client
import json
import logging
import os
import re
import tempfile
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Mapping
from pathlib import Path

from socnav_stream.context.variables import CONTEXT_VARIABLES, prompt_for
from socnav_stream.errors import ContextError, LLMConfigError, LLMQuantisationError, SocnavError

__all__ = [
    "ENV_API_KEY",
    "ENV_BASE_URL",
    "ENV_CACHE",
    "ENV_MODEL",
    "LLMQuantiser",
    "default_cache_path",
    "parse_percentile",
]

ENV_BASE_URL = "SOCNAV_LLM_BASE_URL"
ENV_MODEL = "SOCNAV_LLM_MODEL"
ENV_API_KEY = "SOCNAV_LLM_API_KEY"
ENV_CACHE = "SOCNAV_LLM_CACHE"

TASK_SEPARATOR = "\n\nThe task is: "
CACHE_VERSION = 1
_MAX_BODY = 1 << 20  # a chat completion carrying one integer is tiny; refuse anything absurd
_INTEGER = re.compile(r"[0-9]{1,3}")  # ASCII digits only: str.isdigit() would accept "٤٢" or "²"
_RETRY_STATUS = frozenset({408, 409, 425, 429})  # plus every 5xx; other 4xx (401, 404...) fail at once

logger = logging.getLogger(__name__)


def default_cache_path() -> Path:
    """``$XDG_CACHE_HOME/socnav-stream/llm-context.json``, i.e. ``~/.cache/socnav-stream/...`` by default."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "socnav-stream" / "llm-context.json"


def parse_percentile(reply: object) -> int | None:
    """The reply as an integer 0–100 if it is exactly that after stripping whitespace, else None."""
    if not isinstance(reply, str):
        return None
    text = reply.strip()
    if not _INTEGER.fullmatch(text):
        return None
    value = int(text)
    return value if value <= 100 else None


def _short(text: object, limit: int = 200) -> str:
    s = repr(text)
    return s if len(s) <= limit else s[: limit - 3] + "..."


class _Failure(SocnavError):
    """One failed HTTP exchange; `retry` says whether asking again can help."""

    def __init__(self, message: str, *, retry: bool = True) -> None:
        super().__init__(message)
        self.message = message
        self.retry = retry


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """Never follow redirects: urllib would forward the Authorization header and turn the POST into a GET."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):  # type: ignore[no-untyped-def]
        return None


# ---------------------------------------------------------------- disk cache

_Answers = dict[str, dict[str, dict[str, int]]]  # model -> context -> variable -> value
_PATH_LOCKS: dict[str, threading.Lock] = {}
_PATH_LOCKS_GUARD = threading.Lock()


def _lock_for(path: Path | None) -> threading.Lock:
    if path is None:
        return threading.Lock()
    key = os.path.abspath(path)
    with _PATH_LOCKS_GUARD:
        return _PATH_LOCKS.setdefault(key, threading.Lock())


class _AnswerCache:
    """model -> context (rstripped) -> variable -> integer, in memory and (optionally) in one JSON file.

    Thread-safe (one lock per file path, shared by every instance in the process). Writes merge what is on
    disk first, then replace the file atomically (temp file in the same directory + `os.replace`), so
    concurrent writers lose at most a race, never the file. A file that is not such a cache is never
    overwritten.
    """

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self._lock = _lock_for(path)
        self._answers: _Answers = {}
        self._loaded = path is None

    def _read_disk(self) -> _Answers | None:
        """The file's valid answers ({} when absent); None when the file exists but is not a cache."""
        assert self.path is not None
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return {}
        except (OSError, UnicodeDecodeError) as exc:
            logger.warning("LLM context cache %s unreadable (%s); ignoring it", self.path, exc)
            return None
        try:
            data = json.loads(text)
        except ValueError:
            data = None
        if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(
            data.get("answers"), dict
        ):
            logger.warning("%s is not a socnav-stream LLM context cache (version %d); ignoring it",
                           self.path, CACHE_VERSION)
            return None
        out: _Answers = {}
        for model, contexts in data["answers"].items():
            if not isinstance(contexts, dict):
                continue
            for context, answers in contexts.items():
                if not isinstance(answers, dict):
                    continue
                good = {v: a for v, a in answers.items()
                        if v in CONTEXT_VARIABLES and type(a) is int and 0 <= a <= 100}
                if good:
                    out.setdefault(model, {})[context] = good
        return out

    @staticmethod
    def _merge(into: _Answers, other: Mapping[str, Mapping[str, Mapping[str, int]]]) -> None:
        for model, contexts in other.items():
            for context, answers in contexts.items():
                into.setdefault(model, {}).setdefault(context, {}).update(answers)

    def get(self, model: str, context: str) -> dict[str, int]:
        with self._lock:
            if not self._loaded:
                self._merge(self._answers, self._read_disk() or {})
                self._loaded = True
            return dict(self._answers.get(model, {}).get(context, {}))

    def put(self, model: str, context: str, answers: Mapping[str, int]) -> None:
        with self._lock:
            self._merge(self._answers, {model: {context: answers}})
            if self.path is None:
                return
            on_disk = self._read_disk()
            if on_disk is None:
                logger.warning("not overwriting %s; LLM answers are kept in memory only", self.path)
                return
            self._merge(on_disk, self._answers)
            self._answers = on_disk
            self._write(on_disk)

    def _write(self, answers: _Answers) -> None:
        assert self.path is not None
        doc = {
            "version": CACHE_VERSION,
            "note": "LLM answers for SN26 context quantisation (SN26_SPEC §D.2); not the training quantisation",
            "answers": answers,
        }
        tmp: str | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(doc, fh, ensure_ascii=False, indent=1, sort_keys=True)
                fh.write("\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
            tmp = None
        except OSError as exc:
            logger.warning("cannot write LLM context cache %s (%s); answers are kept in memory only",
                           self.path, exc)
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass


# ---------------------------------------------------------------- the quantiser

class LLMQuantiser:
    """Quantise a context into its 10 values (0–100, `CONTEXT_VARIABLES` order) by asking an LLM.

    Configuration comes from the arguments, else from ``SOCNAV_LLM_BASE_URL`` / ``SOCNAV_LLM_MODEL`` /
    ``SOCNAV_LLM_API_KEY`` (and ``SOCNAV_LLM_CACHE`` for the cache path). The base URL is the API root, e.g.
    ``https://api.openai.com/v1`` or ``http://127.0.0.1:8080/v1``; ``/chat/completions`` is appended unless
    already there. The API key is optional (local servers) and is sent only as ``Authorization: Bearer``;
    it never appears in `repr`, logs or error messages.

    Each variable gets ``1 + retries`` attempts: a reply that is not a bare integer 0–100, an invalid body,
    a timeout, a connection error, HTTP 5xx/408/409/425/429 are retried (transport failures after
    ``retry_delay * attempt`` seconds); other HTTP errors (401, 403, 404...) fail at once. Failure raises
    `LLMQuantisationError` naming the context, the variable and the last reply or error. ``timeout`` bounds
    every socket operation and the reading of the whole reply body.
    """

    def __init__(
        self,
        base_url: str | None = None,
        model: str | None = None,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        retries: int = 3,
        retry_delay: float = 1.0,
        cache_path: str | os.PathLike[str] | None = None,
        use_cache: bool = True,
        env: Mapping[str, str] | None = None,
    ) -> None:
        env = os.environ if env is None else env
        base_url = base_url or env.get(ENV_BASE_URL) or ""
        model = model or env.get(ENV_MODEL) or ""
        if not base_url:
            raise LLMConfigError(f"LLM quantiser: no base URL (pass base_url or set {ENV_BASE_URL})")
        if not model:
            raise LLMConfigError(f"LLM quantiser: no model name (pass model or set {ENV_MODEL})")
        parts = urllib.parse.urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise LLMConfigError(f"LLM quantiser: base URL {base_url!r} is not an http(s) URL")
        if not timeout > 0:
            raise LLMConfigError(f"LLM quantiser: timeout must be > 0 s, got {timeout!r}")
        if retries < 0:
            raise LLMConfigError(f"LLM quantiser: retries must be >= 0, got {retries!r}")
        url = base_url.rstrip("/")
        self.base_url = url
        self.url = url if url.endswith("/chat/completions") else url + "/chat/completions"
        self.model = model
        self._api_key = api_key or env.get(ENV_API_KEY) or None
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.retry_delay = max(0.0, float(retry_delay))
        if use_cache:
            path = Path(cache_path) if cache_path is not None else (
                Path(env[ENV_CACHE]) if env.get(ENV_CACHE) else default_cache_path())
        else:
            path = None
        self.cache_path = path
        self._cache = _AnswerCache(path)
        self._opener = urllib.request.build_opener(_NoRedirect)

    @property
    def label(self) -> str:
        return f"LLM-quantised with {self.model}"

    def __repr__(self) -> str:
        key = "set" if self._api_key else "none"
        return f"LLMQuantiser(url={self.url!r}, model={self.model!r}, api_key={key}, cache={self.cache_path})"

    # -- public

    def quantise(self, context: str) -> tuple[float, ...]:
        """The context's 10 values in `CONTEXT_VARIABLES` order; cached answers are not asked again."""
        key = context.rstrip()
        if not key:
            raise ContextError("cannot LLM-quantise an empty context")
        answers = self._cache.get(self.model, key)
        new: dict[str, int] = {}
        try:
            for variable in CONTEXT_VARIABLES:
                if variable not in answers:
                    new[variable] = self._ask(key, variable)
        finally:  # keep what was learnt even when a later variable fails
            if new:
                self._cache.put(self.model, key, new)
        answers.update(new)
        return tuple(float(answers[v]) for v in CONTEXT_VARIABLES)

    def message_for(self, context: str, variable: str) -> str:
        """The exact user message sent for one variable (the paper's prompt, then the task)."""
        return prompt_for(variable) + TASK_SEPARATOR + context.rstrip()

    # -- internals

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "<api key>") if self._api_key else text

    def _ask(self, context: str, variable: str) -> int:
        message = self.message_for(context, variable)
        attempts = self.retries + 1
        last = "error: none"
        for attempt in range(1, attempts + 1):
            try:
                content = self._request(message)
            except _Failure as failure:
                last = self._redact(failure.message)
                logger.debug("LLM %s, %s, attempt %d/%d: %s", self.model, variable, attempt, attempts, last)
                if not failure.retry:
                    raise LLMQuantisationError(context, variable, attempt, last) from None
                if attempt < attempts and self.retry_delay:
                    time.sleep(self.retry_delay * attempt)
                continue
            value = parse_percentile(content)
            if value is not None:
                return value
            last = "reply " + self._redact(_short(content))
            logger.debug("LLM %s, %s, attempt %d/%d: rejected %s", self.model, variable, attempt, attempts, last)
        raise LLMQuantisationError(context, variable, attempts, last)

    def _request(self, message: str) -> object:
        """POST one chat completion; the content of the first choice (any JSON type), or `_Failure`."""
        body = json.dumps({
            "model": self.model,
            "messages": [{"role": "user", "content": message}],
            "temperature": 0,
        }).encode("utf-8")
        req = urllib.request.Request(self.url, data=body, method="POST", headers={
            "Content-Type": "application/json",
            "Accept": "application/json",
        })
        if self._api_key:
            req.add_unredirected_header("Authorization", f"Bearer {self._api_key}")
        deadline = time.monotonic() + self.timeout
        try:
            with self._opener.open(req, timeout=self.timeout) as resp:
                raw = self._read_body(resp, deadline)
        except urllib.error.HTTPError as exc:
            try:
                snippet = exc.read(300).decode("utf-8", "replace").strip()
            except (OSError, http.client.HTTPException):
                snippet = ""
            retry = exc.code >= 500 or exc.code in _RETRY_STATUS
            raise _Failure(f"error: HTTP {exc.code} {exc.reason}" + (f": {_short(snippet)}" if snippet else ""),
                           retry=retry) from None
        except urllib.error.URLError as exc:
            if isinstance(exc.reason, TimeoutError):
                raise _Failure(f"error: timed out after {self.timeout:g} s") from None
            raise _Failure(f"error: cannot reach {self.url}: {exc.reason}") from None
        except TimeoutError:
            raise _Failure(f"error: timed out after {self.timeout:g} s") from None
        except (OSError, http.client.HTTPException) as exc:
            raise _Failure(f"error: {type(exc).__name__}: {exc}") from None
        try:
            data = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            raise _Failure(f"error: reply body is not JSON: {_short(raw.decode('utf-8', 'replace'))}") from None
        return self._content(data)

    def _read_body(self, resp: http.client.HTTPResponse, deadline: float) -> bytes:
        chunks: list[bytes] = []
        size = 0
        while True:
            if time.monotonic() > deadline:
                raise _Failure(f"error: timed out after {self.timeout:g} s (reply body too slow)")
            chunk = resp.read1(65536)
            if not chunk:
                return b"".join(chunks)
            size += len(chunk)
            if size > _MAX_BODY:
                raise _Failure(f"error: reply body larger than {_MAX_BODY} bytes")
            chunks.append(chunk)

    @staticmethod
    def _content(data: object) -> object:
        try:
            content = data["choices"][0]["message"]["content"]  # type: ignore[index]
        except (KeyError, IndexError, TypeError):
            err = data.get("error") if isinstance(data, dict) else None
            raise _Failure("error: reply has no choices[0].message.content"
                           + (f" (error: {_short(err)})" if err else "")) from None
        if isinstance(content, list):  # content parts: [{"type": "text", "text": "42"}]
            texts = [p.get("text") for p in content if isinstance(p, dict) and p.get("type") == "text"]
            if texts and all(isinstance(t, str) for t in texts):
                return "".join(texts)
        return content
