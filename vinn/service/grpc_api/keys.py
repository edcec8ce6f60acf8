"""The API key on gRPC: every call but the health checks carries `authorization: Bearer KEY`."""
from __future__ import annotations

import grpc

from ..auth import ONE_KEY, Keys
from ..metrics import Metrics

OPEN_METHODS = ("/grpc.health.v1.Health/",)  # the probes need no key


def _authorizations(metadata) -> list[str]:
    return [v for k, v in metadata or () if k == "authorization"]


def bearer(metadata) -> str | None:
    """The call's one `authorization` value; None where it has none or several (refused)."""
    found = _authorizations(metadata)
    return found[0] if len(found) == 1 else None


class KeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for a call without a valid key in its `authorization` metadata
    (`Bearer KEY`), before any of its messages is read; health checks pass."""

    def __init__(self, keys: Keys, metrics: Metrics):
        self.keys, self.metrics = keys, metrics

    async def intercept_service(self, continuation, details):
        handler = await continuation(details)
        if handler is None or not self.keys.required or details.method.startswith(OPEN_METHODS):
            return handler
        if self.keys.client(bearer(details.invocation_metadata)) is not None:
            return handler
        self.metrics.rejected.labels("UNAUTHENTICATED").inc()

        several = len(_authorizations(details.invocation_metadata)) > 1

        async def deny(request, context):
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, ONE_KEY if several else
                                "an API key is required: metadata authorization: Bearer KEY")

        ends = ("stream" if handler.request_streaming else "unary", "stream" if handler.response_streaming else "unary")
        kind = "_".join(ends)
        if handler.response_streaming:
            async def deny_stream(request, context):
                await deny(request, context)
                yield  # pragma: no cover - never reached; makes this an async generator
            return getattr(grpc, f"{kind}_rpc_method_handler")(deny_stream)
        return getattr(grpc, f"{kind}_rpc_method_handler")(deny)
