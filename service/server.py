"""`vinn serve`: one process serving gRPC and REST with the loaded models."""
from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import signal
import sys
import time
from collections.abc import Coroutine

import grpc
import uvicorn
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from .config import ServiceConfig
from .gen.vinn.v1 import vinn_pb2
from .grpc_server import MotionService
from .messages import add_servicer, avatar_frames
from .rest import create_app
from .runtime import Runtime

log = logging.getLogger("vinn.server")
SERVICE = vinn_pb2.DESCRIPTOR.services_by_name["Motion"].full_name


class JsonFormatter(logging.Formatter):
    """Structured logs: one JSON object per line."""

    def format(self, r: logging.LogRecord) -> str:
        d = {"ts": round(time.time(), 3), "level": r.levelname.lower(), "logger": r.name, "msg": r.getMessage()}
        if r.exc_info:
            d["exc"] = self.formatException(r.exc_info)
        return json.dumps(d)


class _Uvicorn(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self):  # the process handles SIGTERM itself (drain first)
        yield


async def _start_grpc(rt: Runtime, cfg: ServiceConfig) -> tuple[grpc.aio.Server, health.aio.HealthServicer, int]:
    """The Motion service, health checking and reflection on one port, serving."""
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", cfg.max_message_bytes),
                                      ("grpc.max_send_message_length", cfg.max_reply_bytes)])
    add_servicer(MotionService(rt), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection([SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME], server)
    port = server.add_insecure_port(f"{cfg.host}:{cfg.grpc_port}")
    await server.start()
    await _set_health(health_servicer, health_pb2.HealthCheckResponse.SERVING)
    return server, health_servicer, port


async def _set_health(servicer: health.aio.HealthServicer, status) -> None:
    for name in ("", SERVICE):
        await servicer.set(name, status)


async def _start_http(rt: Runtime, cfg: ServiceConfig) -> tuple[_Uvicorn, asyncio.Task]:
    http = _Uvicorn(uvicorn.Config(create_app(rt), host=cfg.host, port=cfg.http_port, log_level="warning",
                                   lifespan="off"))
    task = asyncio.create_task(http.serve())
    while not http.started and not task.done():
        await asyncio.sleep(0.01)
    return http, task


async def serve(cfg: ServiceConfig) -> None:
    rt = Runtime(cfg)
    rt.start(encode=avatar_frames)
    # what was loaded stays: out of the collector's sight, a full collection no longer
    # walks the models' objects (without this the real-time clock lost ticks: docs/performance.md)
    gc.collect()
    gc.freeze()
    server, health_servicer, grpc_port = await _start_grpc(rt, cfg)
    http, http_task = await _start_http(rt, cfg)
    log.info(json.dumps({"event": "serving", "grpc_port": grpc_port, "http_port": cfg.http_port,
                         "models": list(rt.models), "default": rt.default,
                         "event_loop": type(asyncio.get_running_loop()).__module__.split(".")[0]}))
    print(f"vinn serving {', '.join(rt.models)} (default {rt.default}): gRPC on {cfg.host}:{grpc_port}, "
          f"HTTP on {cfg.host}:{cfg.http_port}", flush=True)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()

    await rt.drain(lambda: _set_health(health_servicer, health_pb2.HealthCheckResponse.NOT_SERVING))
    http.should_exit = True  # uvicorn finishes in-flight requests (clips) before it returns
    await http_task
    await server.stop(grace=1.0)
    await rt.stop()
    log.info(json.dumps({"event": "stopped"}))


def main(cfg: ServiceConfig) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=cfg.log_level.upper(), handlers=[handler], force=True)
    _run(serve(cfg))


def _run(main_coro: Coroutine) -> None:
    """On uvloop where it is installed (a dependency but on Windows): each of the many small
    steps of the streams' sends costs the event loop less there (docs/performance.md)."""
    try:
        import uvloop
    except ImportError:
        asyncio.run(main_coro)
    else:
        uvloop.run(main_coro)
