"""The service's settings: one typed place, from flags or VINN_* environment variables."""
from __future__ import annotations

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.config import DEFAULT_MODEL


class ServiceConfig(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VINN_")

    host: str = "0.0.0.0"
    grpc_port: int = 50051
    http_port: int = 8000
    model: str = DEFAULT_MODEL
    models: list[str] = Field(default_factory=lambda: [DEFAULT_MODEL, "pfnn"])  # also served
    max_sessions: int = 1000  # avatar and crowd streams together
    max_crowd_avatars: int = 10000
    max_avatars: int = 20000  # in all sessions together (6.5 KB of state each, and their ticks)
    max_advance: int = 600  # frames per lockstep request
    max_pending_frames: int = 6000  # lockstep frames asked for but not yet sent, per stream
    lockstep_lookahead: int = 4  # lockstep ticks computed ahead of what a stream has sent on
    realtime_queue: int = 30  # real-time frames buffered per stream; older ones are dropped
    realtime_catch_up: float = 3.0  # ticks: a clock this far behind skips ahead instead of catching up
    idle_timeout_s: float = 60.0  # a stream that sends nothing and takes no frame this long is closed
    batch_window_ms: float = 1.0  # lockstep: wait this long to batch nearly simultaneous asks
    max_clip_seconds: float = 120.0
    max_clips_per_request: int = 64
    max_request_clip_seconds: float = 640.0  # all clips of one request together (64 of 10 s)
    clip_requests_at_once: int = 2  # generating at once; more wait their turn
    clip_step_frames: int = 10  # clip frames generated between other work on the compute thread
    max_message_bytes: int = 4 * 1024 * 1024  # a request
    max_reply_bytes: int = 64 * 1024 * 1024  # a reply: one tick of 10,000 crowd avatars is about 6.4 MB
    drain_grace_s: float = 10.0  # on SIGTERM: how long live streams may go on
    phase_function: str = "exact"  # exact | nearest50 | linear10 (see README, "The engine")
    dtype: str = "bf16"
    log_level: str = "info"

    def controller(self):
        """The run-time settings every engine and clip of this process shares, so that a
        seed gives the same motion over gRPC and REST."""
        from model.config import ControllerConfig
        return ControllerConfig(phase_function=self.phase_function, dtype=self.dtype)
