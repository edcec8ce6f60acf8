"""The probes and the metrics: GET /healthz (alive), /readyz (ready to serve, or 503 while
starting and draining), /metrics (Prometheus)."""
from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..runtime import Runtime
from .errors import ERRORS
from .schemas import Health


def router(rt: Runtime) -> APIRouter:
    router = APIRouter()
    metrics = rt.metrics

    @router.get("/healthz", response_model=Health, responses={})
    async def healthz():
        return {"status": "alive"}

    @router.get("/readyz", response_model=Health,
                responses={503: {"model": Health, "description": "starting or draining"}})
    async def readyz():
        if rt.ready and not rt.draining:
            return {"status": "ready", "models": list(rt.models)}
        return JSONResponse({"status": "draining" if rt.draining else "starting"}, status_code=503,
                            headers={"Retry-After": "1"})

    @router.get("/metrics", response_class=PlainTextResponse, responses={
        200: {"content": {"text/plain": {"schema": {"type": "string"}}}, "description": "Prometheus text format"},
        401: ERRORS[401]})
    async def prometheus():
        return PlainTextResponse(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return router
