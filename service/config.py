"""The service's settings: one typed place, from flags or VINN_* environment variables."""
from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.config import DEFAULT_MODEL, DTYPE_NAMES, PHASE_FUNCTIONS


class ServiceConfig(BaseSettings):
    """Every setting is checked on start: a bad value stops `vinn serve` with a message."""

    model_config = SettingsConfigDict(env_prefix="VINN_")

    host: str = "0.0.0.0"
    grpc_port: int = Field(50051, ge=0, le=65535)
    http_port: int = Field(8000, ge=0, le=65535)
    model: str = DEFAULT_MODEL
    models: list[str] = Field(default_factory=lambda: [DEFAULT_MODEL, "pfnn"])  # also served
    max_sessions: int = Field(1000, ge=1)  # avatar and crowd streams together
    max_crowd_avatars: int = Field(10000, ge=1)
    max_avatars: int = Field(20000, ge=1)  # in all sessions together (6.5 KB of state each, and their ticks)
    max_advance: int = Field(600, ge=1)  # frames per lockstep request
    max_pending_frames: int = Field(6000, ge=1)  # lockstep frames asked for but not yet sent, per stream
    lockstep_lookahead: int = Field(4, ge=1)  # lockstep ticks computed ahead of what a stream has sent on
    realtime_queue: int = Field(30, ge=1)  # real-time frames buffered per stream; older ones are dropped
    realtime_catch_up: float = Field(3.0, ge=0)  # ticks: a clock this far behind skips ahead instead of catching up
    idle_timeout_s: float = Field(60.0, gt=0)  # a stream that sends nothing and takes no frame this long is closed
    batch_window_ms: float = Field(1.0, ge=0)  # lockstep: wait this long to batch nearly simultaneous asks
    max_clip_seconds: float = Field(120.0, gt=0)
    max_clips_per_request: int = Field(64, ge=1)
    max_request_clip_seconds: float = Field(640.0, gt=0)  # all clips of one request together (64 of 10 s)
    clip_requests_at_once: int = Field(2, ge=1)  # generating at once; more wait their turn
    clip_step_frames: int = Field(10, ge=1)  # clip frames generated between other work on the compute thread
    max_message_bytes: int = Field(4 * 1024 * 1024, ge=1024)  # a request: a gRPC message, a REST body
    max_reply_bytes: int = Field(64 * 1024 * 1024, ge=1024)  # a reply: one tick of 10,000 crowd avatars is about 6.4 MB
    drain_grace_s: float = Field(10.0, ge=0)  # on SIGTERM: how long live streams may go on
    phase_function: Literal[tuple(PHASE_FUNCTIONS)] = "exact"  # see docs/performance.md, "The engine"
    dtype: Literal[DTYPE_NAMES] = "bf16"
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    def controller(self):
        """The run-time settings every engine and clip of this process shares, so that a
        seed gives the same motion over gRPC and REST."""
        from model.config import ControllerConfig
        return ControllerConfig(phase_function=self.phase_function, dtype=self.dtype)
