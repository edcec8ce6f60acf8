"""`vinn serve`: one process serving gRPC and REST with the loaded models."""
from __future__ import annotations

import asyncio
import contextlib
import gc
import json
import logging
import signal
import sys
from collections.abc import Coroutine
from pathlib import Path

import grpc
import uvicorn
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection, reflection_pb2, reflection_pb2_grpc

from ..gen.vinn.v1 import vinn_pb2
from .config import ServiceConfig
from .grpc_api import KeyInterceptor, MotionService
from .http_guard import Guard, raise_file_limit
from .logs import json_logging, tracker_in_json
from .messages import add_servicer, avatar_frames
from .rest import Gate, create_app
from .runtime import Runtime

log = logging.getLogger("vinn.server")
SERVICE = vinn_pb2.DESCRIPTOR.services_by_name["Motion"].full_name


class _Uvicorn(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self):  # the process handles SIGTERM itself (drain first)
        yield


def _grpc_credentials(cfg: ServiceConfig) -> grpc.ServerCredentials | None:
    if not cfg.tls_cert:
        return None
    ca = Path(cfg.tls_client_ca).read_bytes() if cfg.tls_client_ca else None
    return grpc.ssl_server_credentials([(Path(cfg.tls_key).read_bytes(), Path(cfg.tls_cert).read_bytes())],
                                       root_certificates=ca, require_client_auth=ca is not None)


def _grpc_options(cfg: ServiceConfig) -> list[tuple[str, int]]:
    """Message sizes, and what a connection may hold: streams, and pings both ways (a peer
    that stops answering is dropped; one that floods pings gets GOAWAY)."""
    ms = lambda s: round(1000 * s)
    return [("grpc.max_receive_message_length", cfg.max_message_bytes),
            ("grpc.max_send_message_length", cfg.max_reply_bytes),
            ("grpc.max_concurrent_streams", cfg.grpc_max_streams),
            ("grpc.keepalive_time_ms", ms(cfg.grpc_keepalive_s)),
            ("grpc.keepalive_timeout_ms", ms(cfg.grpc_keepalive_timeout_s)),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_recv_ping_interval_without_data_ms", ms(cfg.grpc_min_ping_interval_s)),
            ("grpc.http2.max_ping_strikes", 2)]


async def _start_grpc(rt: Runtime, cfg: ServiceConfig) -> tuple[grpc.aio.Server, health.aio.HealthServicer, int,
                                                                 MotionService]:
    """The Motion service, health checking and reflection on one port, serving."""
    server = grpc.aio.server(interceptors=[KeyInterceptor(rt.keys, rt.metrics)],
                             options=_grpc_options(cfg))
    motion = MotionService(rt)
    add_servicer(motion, server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    _enable_reflection(server, [SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME, REFLECTION_V1])
    creds, address = _grpc_credentials(cfg), f"{cfg.host}:{cfg.grpc_port}"
    port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    await server.start()
    await _set_health(health_servicer, health_pb2.HealthCheckResponse.SERVING)
    return server, health_servicer, port, motion


REFLECTION_V1 = "grpc.reflection.v1.ServerReflection"


def _enable_reflection(server: grpc.aio.Server, names: list[str]) -> None:
    """Server reflection as v1alpha and v1 (grpcurl and current tools ask v1 first).
    grpcio-reflection serves only v1alpha; the two protocols' messages are the same on the
    wire (grpc/reflection/v1/reflection.proto is v1alpha's, renamed), so v1 is the same
    servicer under v1's name."""
    servicer = reflection.aio.ReflectionServicer(names)
    reflection_pb2_grpc.add_ServerReflectionServicer_to_server(servicer, server)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(REFLECTION_V1, {
        "ServerReflectionInfo": grpc.stream_stream_rpc_method_handler(
            servicer.ServerReflectionInfo, request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
            response_serializer=reflection_pb2.ServerReflectionResponse.SerializeToString)}),))


async def _set_health(servicer: health.aio.HealthServicer, status) -> None:
    for name in ("", SERVICE):
        await servicer.set(name, status)


async def _start_http(rt: Runtime, cfg: ServiceConfig) -> tuple[_Uvicorn, asyncio.Task]:
    import ssl

    tls = dict(ssl_certfile=cfg.tls_cert, ssl_keyfile=cfg.tls_key, ssl_ca_certs=cfg.tls_client_ca,
               ssl_cert_reqs=ssl.CERT_REQUIRED if cfg.tls_client_ca else ssl.CERT_NONE) if cfg.tls_cert else {}
    guard = Guard(cfg.http_header_timeout_s, cfg.http_max_connections, cfg.http_linger_s)
    http = _Uvicorn(uvicorn.Config(Gate(create_app(rt), rt), host=cfg.host, port=cfg.http_port, log_level="warning",
                                   log_config=None, access_log=False, lifespan="off", http=guard.protocol(),
                                   timeout_keep_alive=cfg.http_keepalive_s, timeout_graceful_shutdown=2, **tls))
    task = asyncio.create_task(http.serve())
    while not http.started and not task.done():
        await asyncio.sleep(0.01)
    if task.done():
        task.result()  # the port was taken, the certificate unreadable, ...
    return http, task


async def serve(cfg: ServiceConfig) -> None:
    rt = Runtime(cfg)
    rt.start(encode=avatar_frames)
    # what start-up made (modules, models, compiled kernels) lives as long as the process:
    # out of the collector's way, a full collection on the compute threads traverses only
    # what serving makes, not the models' objects (docs/history/performance.md)
    gc.collect()
    gc.freeze()
    server, health_servicer, grpc_port, motion = await _start_grpc(rt, cfg)
    http, http_task = await _start_http(rt, cfg)
    log.info(json.dumps({"event": "serving", "grpc_port": grpc_port, "http_port": cfg.http_port,
                         "models": list(rt.models), "default": rt.default,
                         "event_loop": type(asyncio.get_running_loop()).__module__.split(".")[0]}))
    scheme = "https" if cfg.tls_cert else "http"
    print(f"vinn serving {', '.join(rt.models)} (default {rt.default}): gRPC on {cfg.host}:{grpc_port}, "
          f"{scheme.upper()} on {cfg.host}:{cfg.http_port}{', API keys required' if rt.keys.required else ''}",
          flush=True)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGHUP, lambda: rt.keys.reload() and motion.revoke())
    await stop.wait()

    await rt.drain(lambda: _set_health(health_servicer, health_pb2.HealthCheckResponse.NOT_SERVING))
    http.should_exit = True  # what is still in flight gets timeout_graceful_shutdown, then is cut
    await http_task
    await server.stop(grace=1.0)
    await rt.stop()
    log.info(json.dumps({"event": "stopped"}))


def main(cfg: ServiceConfig) -> None:
    json_logging(cfg.log_level)
    tracker_in_json()
    raise_file_limit()
    # the event loop and two compute threads share the GIL: a thread that wants it gets it
    # after at most this long
    sys.setswitchinterval(cfg.gil_switch_ms / 1000.0)
    _run(serve(cfg))


def _run(main_coro: Coroutine) -> None:
    """On uvloop where it is installed (a dependency but on Windows): each of the many small
    steps of the streams' sends costs the event loop less there (docs/history/performance.md)."""
    try:
        import uvloop
    except ImportError:
        asyncio.run(main_coro)
    else:
        uvloop.run(main_coro)
