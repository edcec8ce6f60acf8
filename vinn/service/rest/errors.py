"""The one error shape of every refusal, `{"detail": [{"loc", "msg", "type"}]}`, and the
handlers that put FastAPI's and Starlette's own errors into it."""
import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

Loc = tuple[str | int, ...]
access = logging.getLogger("vinn.http")


class Refusal(Exception):
    """A 4xx (or 5xx) answer in the one error shape."""

    def __init__(self, status: int, msg: str, loc: Loc = ("body",), kind: str = "value_error",
                 headers: dict | None = None):
        super().__init__(msg)
        self.status, self.msg, self.loc, self.kind, self.headers = status, msg, loc, kind, headers


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description="where: body, query or header, then the field")
    msg: str
    type: str


class ErrorBody(BaseModel):
    detail: list[ErrorItem]


def error_response(status: int, items: list[dict], headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"detail": items}, status_code=status, headers=headers)


MAX_MESSAGE_CHARS = 2000  # an error's text: it may quote what the client sent


def error_item(loc, msg: str, kind: str) -> dict:
    msg = msg if len(msg) <= MAX_MESSAGE_CHARS else msg[:MAX_MESSAGE_CHARS] + " ..."
    return {"loc": [str(x)[:200] if not isinstance(x, int) else x for x in loc][:16], "msg": msg, "type": kind}


def refusals(described: dict[int, str]) -> dict[int, dict]:
    """OpenAPI's responses for these statuses, each in the one error shape."""
    return {status: {"model": ErrorBody, "description": d} for status, d in described.items()}


ERRORS = refusals({401: "no valid API key (Authorization: Bearer KEY)",
                   422: "a field is out of range or contradicts another"})


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed(app: FastAPI, path: str) -> list[str]:
    """The methods some route takes at this path (asked of each route, included routers too)."""
    return sorted(
        {
            m
            for m in METHODS
            for r in app.router.routes
            if r.matches({"type": "http", "path": path, "method": m, "root_path": "", "app": app})[0] == Match.FULL
        }
    )


def install(app: FastAPI) -> None:
    """Every error the app answers, in the one shape."""
    @app.exception_handler(Refusal)
    async def _refused(request: Request, e: Refusal):
        return error_response(e.status, [error_item(e.loc, e.msg, e.kind)], e.headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, e: RequestValidationError):
        return error_response(422, [error_item(err.get("loc", ()), err.get("msg", ""), err.get("type", "value_error"))
                            for err in e.errors()])

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException):
        headers = getattr(e, "headers", None)
        if e.status_code == 405:  # Allow: every method of every route on this path, not the first's
            headers = {**(headers or {}), "Allow": ", ".join(allowed(app, request.url.path))}
        return error_response(e.status_code, [error_item((), str(e.detail), "http_error")], headers)

    @app.exception_handler(Exception)
    async def _failed(request: Request, e: Exception):  # a bug: said in the one shape, logged in full
        access.error("request failed", exc_info=e, extra={"fields": {"path": request.url.path}})
        return error_response(
            500, [error_item((), f"internal error ({type(e).__name__}); the server logged it", "server_error")]
        )
