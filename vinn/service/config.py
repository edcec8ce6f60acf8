"""The service's settings: one typed place, from flags or VINN_* environment variables."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from vinn.config import DEFAULT_MODEL, DTYPE_NAMES, PHASE_FUNCTIONS


class ServiceConfig(BaseSettings):
    """Every setting is checked on start: a bad value stops `vinn serve` with a message."""

    model_config = SettingsConfigDict(env_prefix="VINN_")

    host: str = "127.0.0.1"  # loopback unless told otherwise (the image sets 0.0.0.0)
    grpc_port: int = Field(50051, ge=0, le=65535)
    http_port: int = Field(8000, ge=0, le=65535)
    model: str = DEFAULT_MODEL
    # the models served beside `model` (the default)
    models: list[str] = Field(default_factory=lambda: [DEFAULT_MODEL, "vinn-crowd", "vinn-distilled", "pfnn"])
    max_sessions: int = Field(1000, ge=1)  # avatar and crowd streams together
    max_crowd_avatars: int = Field(10000, ge=1)
    max_avatars: int = Field(20000, ge=1)  # in all sessions together: each holds its state, and the tick's
    # buffers the allocator keeps (docs/contract.md has what a crowd holds an avatar)
    # of max_sessions (a quarter at most), those only real-time streams may take
    realtime_reserve_sessions: int = Field(20, ge=0)
    realtime_reserve_avatars: int = Field(200, ge=0)  # of max_avatars, likewise: crowds cannot fill them
    # a new real-time session waits while ticks take more than this share of a frame, ...
    realtime_admit_share: float = Field(0.8, gt=0, le=1)
    admit_late_ticks: int = Field(3, ge=1)  # ... or this many were late within admit_window_s,
    admit_window_s: float = Field(1.0, gt=0)  # ... or admit_burst sessions came in within it
    admit_burst: int = Field(20, ge=1)
    # above this resident memory new work is refused (503 / RESOURCE_EXHAUSTED)
    max_rss_mb: int | None = Field(None, ge=64)
    max_advance: int = Field(600, ge=1)  # frames per lockstep request
    max_pending_frames: int = Field(6000, ge=1)  # lockstep frames asked for but not yet sent, per stream
    lockstep_lookahead: int = Field(4, ge=1)  # lockstep ticks computed ahead of what a stream has sent on
    realtime_queue: int = Field(30, ge=1)  # real-time frames buffered per stream; older ones are dropped
    realtime_catch_up: float = Field(3.0, ge=0)  # ticks: a clock this far behind skips ahead instead of catching up
    # each real-time frame computed a slot ahead and sent at its slot: steady intervals, a frame more latency
    realtime_ahead: bool = True
    idle_timeout_s: float = Field(60.0, gt=0)  # a stream that sends nothing and takes no frame this long is
    # closed, and so is one whose frame the transport has not taken for this long (flow control held shut)
    max_stream_age_s: float | None = Field(None, gt=0)  # a stream older than this is ended (None: no limit)
    # concurrent gRPC streams per connection (one simulator may hold hundreds)
    grpc_max_streams: int = Field(1000, ge=1)
    grpc_keepalive_s: float = Field(30.0, gt=0)  # the server pings a quiet connection this often ...
    grpc_keepalive_timeout_s: float = Field(10.0, gt=0)  # ... and drops it if the ping is not answered in this
    grpc_min_ping_interval_s: float = Field(10.0, gt=0)  # a client pinging more often is sent GOAWAY
    batch_window_ms: float = Field(1.0, ge=0)  # lockstep: wait this long to batch nearly simultaneous asks
    # a clip is made frame after frame, a request's clips side by side: the two bounds keep the
    # costliest request the schema allows to seconds of work (docs/contract.md, "REST: the schema is the truth")
    max_clip_seconds: float = Field(60.0, gt=0)
    max_request_seconds: float = Field(300.0, gt=0)  # of motion in one request, its clips together
    max_clips_per_request: int = Field(64, ge=1)
    max_skeletons: int = Field(256, ge=1)  # clients' rigs held (POST /skeletons), all clients together
    rig_memory_mb: int = Field(256, ge=16)  # the rig reader's memory for one file (vinn/service/rig_reader.py)
    rig_read_timeout_s: float = Field(5.0, gt=0)  # a file not read by then is refused, its reader restarted
    rig_queue: int = Field(8, ge=1)  # rig files waiting for the reader; more get 429
    max_crowd_skeletons: int = Field(16, ge=1)  # skeletons in one crowd stream (its own and its adds')
    clip_workers: int = Field(1, ge=1)  # processes generating clips, below the real-time clock's priority
    clip_worker_nice: int = Field(19, ge=0, le=19)  # how far below (os.nice)
    clip_chunk_seconds: float = Field(640.0, gt=0)  # a worker holds at most this much motion at once
    clip_queue: int = Field(64, ge=1)  # clip requests waiting or generating in all; more get 429
    crowd_add_chunk: int = Field(500, ge=1)  # avatars added per compute job: ticks run between the chunks
    max_message_bytes: int = Field(4 * 1024 * 1024, ge=1024)  # a request: a gRPC message, a REST body
    max_reply_bytes: int = Field(64 * 1024 * 1024, ge=1024)  # a reply: one tick of a crowd of max_crowd_avatars fits
    drain_grace_s: float = Field(10.0, ge=0)  # on SIGTERM: how long live streams and clips may go on
    http_header_timeout_s: float = Field(10.0, gt=0)  # a connection's request line and headers, in all
    http_body_timeout_s: float = Field(30.0, gt=0)  # a request's body, in all
    http_keepalive_s: float = Field(5.0, gt=0)  # an idle connection between requests
    http_max_connections: int = Field(512, ge=8)  # past it the oldest idle one is closed (probes still answer)
    http_linger_s: float = Field(1.0, ge=0)  # a refused connection's rest read and dropped this long, then closed
    api_keys_file: str | None = None  # one key a line: [NAME] KEY [sessions=N] [avatars=N] [clips=N] [skeletons=N]
    key_max_sessions: int = Field(100, ge=1)  # per key, unless its line says otherwise
    key_max_avatars: int = Field(10000, ge=1)
    key_max_clip_requests: int = Field(8, ge=1)  # waiting or generating at once
    key_max_skeletons: int = Field(32, ge=1)  # rigs held per key (POST /skeletons)
    key_max_skeleton_bytes: int = Field(32 * 1024 * 1024, ge=1024)  # their uploaded files' bytes together, per key
    skeleton_ttl_s: float = Field(7 * 86400.0, gt=0)  # a rig unused this long (no clip, no stream) is dropped
    tls_cert: str | None = None  # PEM: serve gRPC and HTTPS with this certificate chain ...
    tls_key: str | None = None  # ... and key
    tls_client_ca: str | None = None  # PEM: require client certificates signed by this CA (mTLS)
    phase_function: Literal[tuple(PHASE_FUNCTIONS)] = "exact"  # docs/performance.md, "How the engine gets its speed"
    dtype: Literal[DTYPE_NAMES] = "auto"  # bf16 where the CPU has bf16 units, else fp32 (ControllerConfig)
    # sys.setswitchinterval for the server process (Python's own: docs/contract.md)
    gil_switch_ms: float = Field(5.0, gt=0)
    # the lockstep thread's nice: above 0, crowds yield the CPU to real time and to other processes
    lockstep_nice: int = Field(0, ge=0, le=19)
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    @model_validator(mode="after")
    def _tls_pair(self):
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_cert and tls_key go together")
        if self.tls_client_ca and not self.tls_cert:
            raise ValueError("tls_client_ca needs tls_cert and tls_key")
        return self

    def controller(self):
        """The run-time settings every engine and clip of this process shares, so that a
        seed gives the same motion over gRPC and REST."""
        from vinn.config import ControllerConfig
        return ControllerConfig(phase_function=self.phase_function, dtype=self.dtype)


class SumoConfig(BaseSettings):
    """`vinn sumo`: how the bridge steers avatars along SUMO's persons (vinn/tools/sumo_bridge.py)."""

    model_config = SettingsConfigDict(env_prefix="VINN_SUMO_")

    look_ahead_s: float = Field(1.2, gt=0)  # SUMO runs this far ahead of the animation: the trajectory window
    lead_s: float = Field(0.3, ge=0)  # the velocity read this far ahead: the body's lag behind its command
    aim_s: float = Field(0.1, ge=0)  # the pull aims at where the person is this far ahead
    gain: float = Field(2.0, ge=0)  # 1/s: the pull per metre off
    max_speed: float = Field(2.5, gt=0)  # m/s commanded at most
    stand_speed: float = Field(0.05, gt=0)  # m/s: a person slower than this over the look-ahead stands
    stand_move_m: float = Field(0.05, gt=0)  # a standing person moved this far gets a new spot
    jump_m: float = Field(0.25, gt=0)  # m past a walking step: a SUMO jump (a lane change, leaving a stop)
    jump_speed: float = Field(0.8, gt=0)  # m/s: how fast a jump is taken up
    corner_s: float = Field(0.3, ge=0)  # s either side: SUMO's corners are rounded over this window
    face_travel_speed: float = Field(0.3, ge=0)  # m/s: faster, the avatar faces its path's way; slower, SUMO's angle
    warm_s: float = Field(0.8, gt=0)  # an avatar starts this long before its person appears, walking
    # in to meet it (SUMO's persons appear at speed); those frames are not its person's
