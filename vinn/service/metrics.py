"""Prometheus metrics of the service (served at GET /metrics)."""
from __future__ import annotations

from prometheus_client import GC_COLLECTOR, PROCESS_COLLECTOR, CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.parser import text_string_to_metric_families


class Metrics:
    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        for standard in (PROCESS_COLLECTOR, GC_COLLECTOR):  # memory, CPU, open files; collections
            r.register(standard)
        self.sessions = Gauge("vinn_live_sessions", "Live streams", ["clock"], registry=r)
        self.avatars = Gauge("vinn_live_avatars", "Live avatars", ["clock"], registry=r)
        self.frames = Counter("vinn_frames_total", "Avatar frames generated", ["clock"], registry=r)
        self.tick = Histogram("vinn_tick_seconds", "Engine tick latency (one batched pass)", ["clock"],
                              buckets=(.0005, .001, .002, .004, .008, .012, .016, .025, .05, .1, .25), registry=r)
        self.retarget = Histogram("vinn_retarget_seconds", "One rig's retargeting of a tick's avatars on it",
                                  buckets=(.0005, .001, .002, .004, .008, .016, .05, .1), registry=r)
        self.batch = Histogram("vinn_batch_avatars", "Avatars per engine tick", ["clock"],
                               buckets=(1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000), registry=r)
        self.dropped = Counter("vinn_dropped_frames_total", "Real-time frames dropped for slow readers",
                               registry=r)
        self.late = Counter("vinn_late_ticks_total", "Real-time ticks that missed their slot", registry=r)
        self.clips = Counter("vinn_clip_requests_total", "POST /clips requests", ["status"], registry=r)
        self.clips_busy = Gauge("vinn_clip_requests_in_flight", "Clip requests waiting or generating (the HPA's "
                                "second signal)", registry=r)
        self.clip_seconds = Histogram("vinn_clip_request_seconds", "POST /clips latency",
                                      buckets=(.05, .1, .2, .3, .5, 1, 2, 5, 10, 30, 60), registry=r)
        self.rejected = Counter("vinn_rejected_requests_total", "Requests refused", ["code"], registry=r)
        self.requests = Counter("vinn_client_requests_total", "REST requests and gRPC calls by client (the "
                                "name of its API key) and outcome", ["client", "api", "status"], registry=r)


def read(text: str, name: str, **labels: str) -> float:
    """The sum of a /metrics page's samples of this name whose labels include these: for
    the clients of a server process (tests, benchmarks)."""
    return sum(smp.value for fam in text_string_to_metric_families(text) for smp in fam.samples
               if smp.name == name and labels.items() <= smp.labels.items())
