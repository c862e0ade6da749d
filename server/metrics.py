"""Prometheus metrics, one registry per app (so tests and workers do not share state).

With several worker processes each serves its own counters; scrape every worker
or run one per container.
"""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "assetbridge_requests_total", "HTTP requests", ["method", "route", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "assetbridge_request_seconds",
            "HTTP request latency",
            ["route"],
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5),
            registry=self.registry,
        )
        self.bridges = Counter(
            "assetbridge_bridges_total", "bridges answered", ["library", "method", "empty"], registry=self.registry
        )
        self.bridge_fast_path = Counter(
            "assetbridge_bridge_fast_path_total",
            "bridge requests at the fast path: answered there, or handed on to the route (a key to look up, an error)",
            ["outcome"],
            registry=self.registry,
        )
        self.submissions = Counter(
            "assetbridge_submissions_total", "asset submissions", ["action"], registry=self.registry
        )
        self.merges = Counter("assetbridge_merges_total", "assets merged under the budget", registry=self.registry)
        self.library_size = Gauge(
            "assetbridge_library_size", "assets in a library", ["library"], registry=self.registry
        )

    def render(self, sizes: dict[str, int]) -> bytes:
        self.library_size.clear()
        for name, size in sizes.items():
            self.library_size.labels(library=name).set(size)
        return generate_latest(self.registry)
