"""Prometheus metrics of one app instance (its own registry, so apps never share counters)."""

from __future__ import annotations

from collections.abc import Mapping

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
)

# Stage latencies run from ~0.1 ms (serialize) to seconds (a slow pair solve or a deep queue).
STAGE_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0,
    2.5, 5.0, 10.0,
)  # fmt: skip


class Metrics:
    """Stage histograms, request counts by status, in-flight / queue gauges, stream drops."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        self.stage_seconds = Histogram(
            "monopair_stage_seconds",
            "Time spent per request stage (upload_read, image_decode, ..., total)",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=self.registry,
        )
        self.requests = Counter(
            "monopair_requests",
            "HTTP requests answered, by route template and status code",
            ["route", "status"],
            registry=self.registry,
        )
        self.in_flight = Gauge(
            "monopair_in_flight", "Detections running on a worker now", registry=self.registry
        )
        self.queued = Gauge(
            "monopair_queue_depth",
            "Detections admitted and waiting for a worker",
            registry=self.registry,
        )
        self.stream_frames = Counter(
            "monopair_stream_frames",
            "WebSocket frames received",
            registry=self.registry,
        )
        self.stream_dropped = Counter(
            "monopair_stream_dropped_frames",
            "WebSocket frames dropped because the client sent faster than the service ran",
            registry=self.registry,
        )
        self.ready = Gauge(
            "monopair_ready", "1 once the model is loaded and warmed up", registry=self.registry
        )

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stage_seconds.labels(stage=stage).observe(ms / 1000.0)

    def render(self) -> bytes:
        return generate_latest(self.registry)
