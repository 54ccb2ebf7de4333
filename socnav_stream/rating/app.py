"""The rating web app (Starlette): invitation-token authentication, strict request validation, static pages.

Routes: `GET /r/<token>` the single-page app (plain HTML + JS, `static/`); `GET /api/state`,
`POST /api/consent`, `POST /api/instructions`, `POST /api/demographics`, `GET /api/item/<position>`,
`POST /api/answer`, `POST /api/finish` ("send"), `POST /api/cancel` (wipe one's own answers and restart);
`GET /healthz`. Every `/api/` call needs `Authorization: Bearer
<token>` (403 without a known token) and acts on that token's rater only. Every POST body must be a JSON
object of exactly the documented fields, at most `MAX_BODY` bytes: anything else is 422 with a reason and
nothing is stored.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.gzip import GZipMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from socnav_stream.errors import RatingAppError, SocnavError
from socnav_stream.rating.service import COUNTRIES, GENDERS, RatingService
from socnav_stream.rating.store import RaterRow

STATIC = Path(__file__).resolve().parent / "static"
MAX_BODY = 4096
"""Largest accepted POST body (bytes); an answer is well under 200."""

_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
                               "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class Consent(_Strict):
    accept: Literal[True]


class Seen(_Strict):
    seen: Literal[True]


class Demographics(_Strict):
    country: Annotated[str, Field(min_length=2, max_length=2)]
    age: Annotated[int, Field(ge=18, le=120)]
    gender: Literal["female", "male", "non-binary", "transgender", "other", "not-say"]


class Answer(_Strict):
    position: Annotated[int, Field(ge=0, le=100_000)]
    score: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
    time_to_answer: Annotated[float, Field(ge=0.0, le=86_400.0, allow_inf_nan=False)] | None = None
    replays: Annotated[int, Field(ge=0, le=10_000)] = 0
    watched: Literal[True]


class Finish(_Strict):
    confirm: Literal[True]


assert tuple(Demographics.model_fields["gender"].annotation.__args__) == GENDERS  # type: ignore[union-attr]


def _error(status: int, reason: str) -> JSONResponse:
    return JSONResponse({"error": reason}, status_code=status)


class _Invalid(SocnavError):
    """A request body that fails validation (private: always answered with 422)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


async def _body(request: Request, model: type[_Strict]) -> Any:
    """The validated body, or `_Invalid` (size, content type, JSON, fields) with a one-line reason."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "application/json":
        raise _Invalid(f"content type must be application/json, not {ctype or 'none'!r}")
    declared = request.headers.get("content-length")
    if declared is not None and (not declared.isdigit() or int(declared) > MAX_BODY):
        raise _Invalid(f"body larger than {MAX_BODY} bytes")
    data = bytearray()
    async for chunk in request.stream():
        data += chunk
        if len(data) > MAX_BODY:
            raise _Invalid(f"body larger than {MAX_BODY} bytes")
    try:
        raw = json.loads(bytes(data).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise _Invalid(f"not JSON: {str(exc)[:100]}") from None
    if not isinstance(raw, dict):
        raise _Invalid("expected a JSON object")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "body"
        raise _Invalid(f"{where}: {first.get('msg', 'invalid')}"[:200]) from None


class _SecurityHeaders:
    """Adds `_HEADERS` to every response (pages are self-contained: scripts and styles from `/static/` only)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def wrapped(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                have = {k.lower() for k, _ in headers}
                for k, v in _HEADERS.items():
                    if k.lower().encode() not in have:
                        headers.append((k.lower().encode(), v.encode()))
                message["headers"] = headers
            await send(message)

        await self.app(scope, receive, wrapped)


def create_app(service: RatingService) -> ASGIApp:
    """The ASGI app over `service` (serve it with uvicorn)."""
    store = service.store

    async def rater_of(request: Request) -> RaterRow | None:
        auth = request.headers.get("authorization", "")
        if not auth.startswith("Bearer "):
            return None
        return await run_in_threadpool(store.rater_for_token, auth[7:].strip())

    def api(handler: Any, model: type[_Strict] | None = None) -> Any:
        async def endpoint(request: Request) -> Response:
            rater = await rater_of(request)
            if rater is None:
                return _error(403, "a valid invitation token is needed (Authorization: Bearer TOKEN)")
            body = None
            if model is not None:
                try:
                    body = await _body(request, model)
                except _Invalid as exc:
                    return _error(422, exc.reason)
            try:
                return await run_in_threadpool(handler, request, rater, body)
            except RatingAppError as exc:
                return _error(422, str(exc))

        return endpoint

    def state(_: Request, rater: RaterRow, __: Any) -> Response:
        return JSONResponse(service.state(rater))

    def consent(_: Request, rater: RaterRow, __: Consent) -> Response:
        import time

        if rater.consent_at is None:
            store.update_rater(rater.rater, consent_at=time.time())
        return JSONResponse(service.state(store.rater(rater.rater) or rater))

    def instructions(_: Request, rater: RaterRow, __: Seen) -> Response:
        import time

        if rater.consent_at is None:
            raise RatingAppError("consent first")
        if rater.instructions_at is None:
            store.update_rater(rater.rater, instructions_at=time.time())
        return JSONResponse(service.state(store.rater(rater.rater) or rater))

    def demographics(_: Request, rater: RaterRow, body: Demographics) -> Response:
        import time

        if rater.instructions_at is None:
            raise RatingAppError("consent and instructions first")
        if body.country not in COUNTRIES:
            raise RatingAppError(f"country: {body.country!r} is not an ISO 3166-1 alpha-2 code")
        store.update_rater(rater.rater, demographics=body.model_dump(), demographics_at=time.time())
        return JSONResponse(service.state(store.rater(rater.rater) or rater))

    def item(request: Request, rater: RaterRow, _: Any) -> Response:
        if rater.demographics is None:
            raise RatingAppError("demographics first")
        text = request.path_params["position"]
        if not (text.isascii() and text.isdigit()) or len(text) > 6:
            raise RatingAppError("position must be a small non-negative integer")
        return Response(service.item(rater, int(text)), media_type="application/json")

    def answer(_: Request, rater: RaterRow, body: Answer) -> Response:
        if rater.demographics is None:
            raise RatingAppError("demographics first")
        return JSONResponse(service.answer(rater, body.position, body.score, body.time_to_answer, body.replays))

    def finish(_: Request, rater: RaterRow, __: Finish) -> Response:
        import time

        if rater.finished_at is None:
            store.update_rater(rater.rater, finished_at=time.time())
        return JSONResponse(service.state(store.rater(rater.rater) or rater))

    def cancel(_: Request, rater: RaterRow, __: Finish) -> Response:
        store.wipe(rater.rater)
        return JSONResponse(service.state(store.rater(rater.rater) or rater))

    async def page(request: Request) -> Response:
        rater = await run_in_threadpool(store.rater_for_token, request.path_params["token"])
        if rater is None:
            return PlainTextResponse("403: this invitation link is not valid.", status_code=403)
        return FileResponse(STATIC / "index.html", media_type="text/html")

    async def root(_: Request) -> Response:
        return PlainTextResponse("403: rating needs an invitation link (/r/TOKEN).", status_code=403)

    async def healthz(_: Request) -> Response:
        return PlainTextResponse("ok")

    routes = [
        Route("/", root),
        Route("/healthz", healthz),
        Route("/r/{token}", page),
        Route("/api/state", api(state)),
        Route("/api/consent", api(consent, Consent), methods=["POST"]),
        Route("/api/instructions", api(instructions, Seen), methods=["POST"]),
        Route("/api/demographics", api(demographics, Demographics), methods=["POST"]),
        Route("/api/item/{position}", api(item)),
        Route("/api/answer", api(answer, Answer), methods=["POST"]),
        Route("/api/finish", api(finish, Finish), methods=["POST"]),
        Route("/api/cancel", api(cancel, Finish), methods=["POST"]),
        Mount("/static", app=StaticFiles(directory=STATIC), name="static"),
    ]
    # scenes are JSON of every frame (~140 KB for 40 s of a 10 Hz episode): gzip cuts them ~5x
    return _SecurityHeaders(Starlette(routes=routes, middleware=[Middleware(GZipMiddleware, minimum_size=2048)]))
