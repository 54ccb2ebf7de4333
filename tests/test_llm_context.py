"""LLMQuantiser against a real local HTTP server speaking the OpenAI chat-completions protocol."""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from socnav_stream.context import (
    CONTEXT_VARIABLES,
    QUERY_PHRASES,
    LLMQuantiser,
    parse_csv,
    parse_percentile,
    prompt_for,
    resolve_context,
)
from socnav_stream.errors import ContextError, LLMConfigError, LLMQuantisationError, UnknownContextError

KEY = "sk-test-secret-0123456789"
MODEL = "test-model"
OTHER = "other-model"
CONTEXT = "A delivery robot is navigating in a museum."
NEW_CONTEXT = "A window-cleaning robot is crossing a crowded atrium."
VALUES = {v: 11 + 7 * i for i, v in enumerate(CONTEXT_VARIABLES)}  # distinct per variable: order is checked


@dataclass
class Reply:
    status: int = 200
    content: object = "use-default"
    body: bytes | None = None  # raw body, overrides content
    delay: float = 0.0
    trickle: bool = False  # send the body one byte every 50 ms
    headers: dict[str, str] = field(default_factory=dict)


@dataclass
class Seen:
    path: str
    headers: dict[str, str]
    body: dict | None

    @property
    def content(self) -> str:
        assert self.body is not None
        return self.body["messages"][0]["content"]

    @property
    def variable(self) -> str:
        (var,) = [v for v in CONTEXT_VARIABLES if self.content.startswith(prompt_for(v) + "\n\nThe task is: ")]
        return var


class FakeLLM:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.requests: list[Seen] = []
        self.queue: list[Reply] = []  # consumed first, one per request
        self.always: Reply | None = None  # then this, if set, else a correct integer reply
        self.base_url = ""

    def next_reply(self, seen: Seen) -> Reply:
        with self.lock:
            self.requests.append(seen)
            if self.queue:
                return self.queue.pop(0)
            if self.always is not None:
                return self.always
        return Reply()

    @staticmethod
    def correct(seen: Seen) -> str:
        value = VALUES[seen.variable] + (1 if seen.body and seen.body.get("model") == OTHER else 0)
        return str(value)


class Handler(BaseHTTPRequestHandler):
    def log_message(self, *args: object) -> None:
        pass

    def do_POST(self) -> None:
        fake: FakeLLM = self.server.fake  # type: ignore[attr-defined]
        raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        try:
            body = json.loads(raw)
        except ValueError:
            body = None
        seen = Seen(self.path, {k.lower(): v for k, v in self.headers.items()}, body)
        reply = fake.next_reply(seen)
        if reply.delay and fake.stop.wait(reply.delay):
            return
        if reply.body is not None:
            payload = reply.body
        else:
            content = fake.correct(seen) if reply.content == "use-default" else reply.content
            payload = json.dumps({
                "id": "chatcmpl-1", "object": "chat.completion", "model": body and body.get("model"),
                "choices": [{"index": 0, "message": {"role": "assistant", "content": content},
                             "finish_reason": "stop"}],
            }).encode()
        if reply.trickle:
            payload = payload + b" " * 400
        try:
            self.send_response(reply.status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(payload)))
            for k, v in reply.headers.items():
                self.send_header(k, v)
            self.end_headers()
            if reply.trickle:
                for i in range(len(payload)):
                    if fake.stop.wait(0.05):
                        return
                    self.wfile.write(payload[i:i + 1])
                    self.wfile.flush()
            else:
                self.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):
            pass


@pytest.fixture
def fake():
    f = FakeLLM()
    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.block_on_close = False  # slow handlers must not hold up teardown
    server.fake = f  # type: ignore[attr-defined]
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    f.base_url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    yield f
    f.stop.set()
    server.shutdown()
    server.server_close()
    thread.join(5)


@pytest.fixture
def make(fake, tmp_path):
    def _make(**kw: object) -> LLMQuantiser:
        args: dict[str, object] = dict(base_url=fake.base_url, model=MODEL, api_key=KEY, timeout=5.0, retries=3,
                                       retry_delay=0.0, cache_path=tmp_path / "cache.json", env={})
        args.update(kw)
        return LLMQuantiser(**args)  # type: ignore[arg-type]

    return _make


def expected(model: str = MODEL) -> tuple[float, ...]:
    return tuple(float(VALUES[v] + (model == OTHER)) for v in CONTEXT_VARIABLES)


# ---------------------------------------------------------------- protocol

def test_quantise_asks_each_variable_once_in_order(fake, make):
    q = make()
    assert q.label == "LLM-quantised with test-model"
    assert q.quantise(CONTEXT + "  \n") == expected()
    assert [r.variable for r in fake.requests] == list(CONTEXT_VARIABLES)
    for seen, var in zip(fake.requests, CONTEXT_VARIABLES, strict=True):
        assert seen.path == "/v1/chat/completions"
        assert seen.headers["authorization"] == f"Bearer {KEY}"
        assert seen.headers["content-type"] == "application/json"
        assert seen.body is not None
        assert seen.body["model"] == MODEL
        assert seen.body["temperature"] == 0
        assert len(seen.body["messages"]) == 1 and seen.body["messages"][0]["role"] == "user"
        assert QUERY_PHRASES[var] in seen.content
        assert "<VARIABLE>" not in seen.content
        assert seen.content == prompt_for(var) + "\n\nThe task is: " + CONTEXT  # context right-trimmed


def test_configuration_from_environment(fake, tmp_path):
    env = {"SOCNAV_LLM_BASE_URL": fake.base_url + "/", "SOCNAV_LLM_MODEL": MODEL, "SOCNAV_LLM_API_KEY": KEY,
           "SOCNAV_LLM_CACHE": str(tmp_path / "env-cache.json")}
    q = LLMQuantiser(env=env, retry_delay=0)
    assert q.url == fake.base_url + "/chat/completions" and q.model == MODEL
    assert q.quantise(CONTEXT) == expected()
    assert fake.requests[0].headers["authorization"] == f"Bearer {KEY}"
    assert (tmp_path / "env-cache.json").is_file()
    assert KEY not in repr(q) and "api_key=set" in repr(q)


def test_no_key_sends_no_authorization_header(fake, make):
    make(api_key=None).quantise(CONTEXT)
    assert all("authorization" not in r.headers for r in fake.requests)


def test_bad_configuration(tmp_path):
    with pytest.raises(LLMConfigError, match="SOCNAV_LLM_BASE_URL"):
        LLMQuantiser(model=MODEL, env={})
    with pytest.raises(LLMConfigError, match="SOCNAV_LLM_MODEL"):
        LLMQuantiser(base_url="http://127.0.0.1:1/v1", env={})
    with pytest.raises(LLMConfigError, match="not an http"):
        LLMQuantiser(base_url="file:///etc", model=MODEL, env={})
    with pytest.raises(ContextError, match="empty context"):
        LLMQuantiser(base_url="http://127.0.0.1:1/v1", model=MODEL, env={}, use_cache=False).quantise("  ")


# ---------------------------------------------------------------- replies and retries

@pytest.mark.parametrize("reply", ["42", " 42\n", "0", "100", "007"])
def test_parse_percentile_accepts_bare_integers(reply):
    assert parse_percentile(reply) == int(reply)


@pytest.mark.parametrize("reply", ["7 out of 10", "42.", "about 50", "101", "", "  ", "-5", "+5", "55.5", "4 2",
                                   "٤٢", "1000", None, 42, ["42"]])
def test_parse_percentile_rejects_everything_else(reply):
    assert parse_percentile(reply) is None


BAD_THEN_GOOD = {
    "prose": Reply(content="7 out of 10"),
    "trailing-dot": Reply(content="42."),
    "about": Reply(content="about 50"),
    "out-of-range": Reply(content="101"),
    "float": Reply(content="55.5"),
    "empty": Reply(content=""),
    "null-content": Reply(content=None),
    "invalid-json": Reply(body=b"{not json"),
    "no-choices": Reply(body=b'{"object": "chat.completion"}'),
    "http-500": Reply(status=500, body=b'{"error": "overloaded"}'),
    "http-429": Reply(status=429, body=b'{"error": "rate limited"}'),
}


@pytest.mark.parametrize("bad", list(BAD_THEN_GOOD.values()), ids=list(BAD_THEN_GOOD))
def test_bad_reply_is_retried(fake, make, bad):
    fake.queue = [bad]
    assert make().quantise(CONTEXT) == expected()
    assert len(fake.requests) == 11
    assert [r.variable for r in fake.requests[:2]] == ["urgency", "urgency"]


def test_always_malformed_fails_with_a_clear_error(fake, make, caplog):
    fake.queue = [Reply()]  # urgency fine, then importance never is
    fake.always = Reply(content="about 50")
    with caplog.at_level(logging.DEBUG, logger="socnav_stream"), pytest.raises(LLMQuantisationError) as err:
        make(retries=2).quantise(CONTEXT)
    assert isinstance(err.value, ContextError)
    assert len(fake.requests) == 1 + 3
    assert (err.value.context, err.value.variable, err.value.attempts) == (CONTEXT, "importance", 3)
    msg = str(err.value)
    assert CONTEXT in msg and "'importance'" in msg and "'about 50'" in msg and "3 attempt" in msg
    assert KEY not in msg and KEY not in caplog.text


def test_http_errors_name_the_status(fake, make):
    fake.always = Reply(status=503, body=b"busy")
    with pytest.raises(LLMQuantisationError, match=r"urgency.*HTTP 503.*busy"):
        make(retries=1).quantise(CONTEXT)
    assert len(fake.requests) == 2


def test_client_errors_are_not_retried_and_the_key_is_redacted(fake, make, caplog):
    fake.always = Reply(status=401, body=f"invalid key: Bearer {KEY}".encode())
    with caplog.at_level(logging.DEBUG, logger="socnav_stream"), pytest.raises(LLMQuantisationError) as err:
        make().quantise(CONTEXT)
    assert len(fake.requests) == 1
    assert "HTTP 401" in str(err.value) and "<api key>" in str(err.value)
    assert KEY not in str(err.value) and KEY not in caplog.text


def test_redirects_are_not_followed(fake, make):
    fake.always = Reply(status=307, body=b"", headers={"Location": "http://127.0.0.1:9/steal"})
    with pytest.raises(LLMQuantisationError, match="HTTP 307"):
        make().quantise(CONTEXT)
    assert len(fake.requests) == 1


def test_slow_server_times_out_quickly(fake, make):
    fake.always = Reply(delay=5.0)
    t0 = time.monotonic()
    with pytest.raises(LLMQuantisationError, match=r"urgency.*timed out after 0.3 s"):
        make(timeout=0.3, retries=1).quantise(CONTEXT)
    assert time.monotonic() - t0 < 2.0
    assert len(fake.requests) == 2


def test_trickling_body_times_out_quickly(fake, make):
    fake.always = Reply(trickle=True)  # every recv succeeds, the whole body would take ~20 s
    t0 = time.monotonic()
    with pytest.raises(LLMQuantisationError, match="timed out"):
        make(timeout=0.3, retries=0).quantise(CONTEXT)
    assert time.monotonic() - t0 < 2.0


def test_unreachable_server_fails_cleanly(tmp_path):
    q = LLMQuantiser(base_url="http://127.0.0.1:1/v1", model=MODEL, env={}, retries=1, retry_delay=0,
                     timeout=1.0, cache_path=tmp_path / "c.json")
    with pytest.raises(LLMQuantisationError, match="cannot reach"):
        q.quantise(CONTEXT)


# ---------------------------------------------------------------- cache

def test_cache_second_call_and_new_instance_make_no_requests(fake, make, tmp_path):
    assert make().quantise(CONTEXT) == expected()
    assert make().quantise(CONTEXT + " ") == expected()  # new instance, same file, rstripped key
    q = make()
    q.quantise(CONTEXT)
    q.quantise(CONTEXT)
    assert len(fake.requests) == 10
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.json"]  # no temp files left behind
    doc = json.loads((tmp_path / "cache.json").read_text())
    assert doc["answers"][MODEL][CONTEXT] == VALUES


def test_cache_is_keyed_by_model(fake, make, tmp_path):
    make().quantise(CONTEXT)
    assert make(model=OTHER).quantise(CONTEXT) == expected(OTHER)
    assert len(fake.requests) == 20
    assert all(r.body and r.body["model"] == OTHER for r in fake.requests[10:])
    fake.requests.clear()
    assert make().quantise(CONTEXT) == expected()  # both models survive in one file
    assert make(model=OTHER).quantise(CONTEXT) == expected(OTHER)
    assert fake.requests == []
    assert set(json.loads((tmp_path / "cache.json").read_text())["answers"]) == {MODEL, OTHER}


def test_partial_answers_are_kept_after_a_failure(fake, make):
    fake.queue = [Reply(), Reply(), Reply()]
    fake.always = Reply(content="no idea")
    with pytest.raises(LLMQuantisationError, match="'distance_from_human'"):
        make(retries=0).quantise(CONTEXT)
    fake.always = None
    fake.requests.clear()
    assert make().quantise(CONTEXT) == expected()
    assert [r.variable for r in fake.requests] == list(CONTEXT_VARIABLES[3:])


def test_concurrent_quantisation_shares_one_cache_file(fake, make):
    contexts = [f"{CONTEXT} Case {i}." for i in range(4)]
    q = make()
    errors: list[BaseException] = []

    def run(ctx: str) -> None:
        try:
            assert q.quantise(ctx) == expected()
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(c,)) for c in contexts]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert not errors and len(fake.requests) == 40
    fresh = make()
    for c in contexts:
        assert fresh.quantise(c) == expected()
    assert len(fake.requests) == 40


def test_foreign_cache_file_is_not_overwritten(fake, make, tmp_path):
    path = tmp_path / "notes.json"
    path.write_text("my notes")
    assert make(cache_path=path).quantise(CONTEXT) == expected()
    assert path.read_text() == "my notes"


# ---------------------------------------------------------------- resolve_context

def test_resolve_precedence_with_table_and_quantiser(fake, make):
    table = parse_csv("context," + ",".join(CONTEXT_VARIABLES) + f"\n{CONTEXT}," + ",".join(["50"] * 10) + "\n",
                      "ctx.csv")
    q = make()
    r = resolve_context(values=[1] * 10, text=NEW_CONTEXT, table=table, quantiser=q)
    assert r.values == (1.0,) * 10 and r.source == "explicit values"
    r = resolve_context(text=CONTEXT + "  ", table=table, quantiser=q)
    assert r.values == (50.0,) * 10 and r.source == "table ctx.csv" and r.text == CONTEXT
    assert fake.requests == []  # the table wins: no LLM query for a known context
    r = resolve_context(file_context=NEW_CONTEXT + "\n", table=table, quantiser=q)
    assert r.values == expected() and r.text == NEW_CONTEXT
    assert r.source == "LLM-quantised with test-model" and r.as_dict()["source"] == r.source
    assert len(fake.requests) == 10
    r = resolve_context(text=NEW_CONTEXT, quantiser=q)  # no table at all
    assert r.values == expected() and r.source == q.label
    assert len(fake.requests) == 10  # cached
    with pytest.raises(UnknownContextError) as err:
        resolve_context(text=NEW_CONTEXT, table=table)
    assert err.value.nearest == [CONTEXT] and CONTEXT in str(err.value)
    with pytest.raises(ContextError, match="needs a context table"):
        resolve_context(text=NEW_CONTEXT)
    with pytest.raises(ContextError, match="no context"):
        resolve_context(table=table, quantiser=q)


def test_resolve_propagates_quantiser_failure(fake, make):
    fake.always = Reply(content="seventy")
    with pytest.raises(LLMQuantisationError, match="seventy"):
        resolve_context(text=NEW_CONTEXT, quantiser=make(retries=0))
