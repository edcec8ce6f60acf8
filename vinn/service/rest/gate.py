"""What stands in front of every route: the API key and one JSON log line per request (Gate),
the client it found (client_of), and the memory mark past which new work is refused (shed)."""
import time

from fastapi import Request

from ..auth import ANONYMOUS, ONE_KEY, PROBES, Client
from ..runtime import Runtime
from .errors import Refusal, access, error_item, error_response


def client_of(request: Request) -> Client:
    return request.scope.get("state", {}).get("client", ANONYMOUS)


def shed(rt: Runtime) -> None:
    """503 for new work while the process's memory is above its mark (Runtime.over_memory)."""
    if (why := rt.over_memory()) is not None:
        raise Refusal(503, why, ("body",), "unavailable", {"Retry-After": "5"})


class Gate:
    """ASGI middleware in front of everything: the API key (the probes are open), and one
    JSON log line per request naming its client."""

    def __init__(self, app, rt: Runtime):
        self.app, self.rt = app, rt

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0, seen = time.perf_counter(), {"status": 0, "bytes": 0}
        raw = scope.get("headers") or []
        names = [k for k, _ in raw]
        open_path = scope["path"] in PROBES
        auth = [v for k, v in raw if k == b"authorization"]
        client = ANONYMOUS if open_path else None if len(auth) > 1 else \
            self.rt.keys.client((auth or [b""])[0].decode("latin-1"))
        scope.setdefault("state", {})["client"] = client

        async def sending(message):
            if message["type"] == "http.response.start":
                seen["status"] = message["status"]
            elif message["type"] == "http.response.body":
                seen["bytes"] += len(message.get("body", b""))
            await send(message)
        try:
            if b"transfer-encoding" in names and b"content-length" in names:  # request smuggling's shape
                await error_response(400, [error_item(("header", "transfer-encoding"), "a request may not carry both "
                                         "Transfer-Encoding and Content-Length", "bad_request")],
                             {"Connection": "close"})(scope, receive, sending)
            elif client is None:
                self.rt.metrics.rejected.labels("UNAUTHENTICATED").inc()
                await error_response(401, [error_item(("header", "authorization"), ONE_KEY if len(auth) > 1 else
                                         "an API key is required: Authorization: Bearer KEY", "unauthenticated")],
                             {"WWW-Authenticate": 'Bearer realm="vinn"'})(scope, receive, sending)
            else:
                await self.app(scope, receive, sending)
        except Exception:
            if seen["status"] != 500:  # answered 500 and logged by the app's handler: not again by uvicorn
                raise
        finally:
            self.rt.metrics.requests.labels(client.name if client else "unauthenticated", "rest",
                                            str(seen["status"])).inc()
            if not (open_path and seen["status"] == 200):  # probes every few seconds: only their failures
                access.info("request", extra={"fields": {
                    "client": client.name if client else "unauthenticated", "peer": (scope.get("client") or ["?"])[0],
                    "method": scope["method"], "path": scope["path"], "status": seen["status"],
                    "duration_ms": round(1000 * (time.perf_counter() - t0), 1), "bytes": seen["bytes"],
                    **({"clips": scope["state"]["clips"]} if "clips" in scope["state"] else {})}})
