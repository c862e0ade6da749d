"""Prometheus metrics, one registry per app (so tests and apps in one process do not share state).

With several worker processes (`assetbridge serve --workers N`), serve points every worker at one
folder (MULTIPROCESS_VARIABLE, prometheus_client's multiprocess mode): each worker writes its
counters there, and whichever worker answers /metrics reads and sums all of them, so one scrape
counts every request of every worker. The library sizes are read from the database at each
scrape, so they are the same whichever worker answers and never go through those files.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.registry import Collector

# prometheus_client's own variable: read when it is first imported, so serve sets it before the workers start.
MULTIPROCESS_VARIABLE = "PROMETHEUS_MULTIPROC_DIR"


class LibrarySizes(Collector):
    """assetbridge_library_size, from the sizes read at this scrape."""

    def __init__(self, sizes: dict[str, int]) -> None:
        self.sizes = sizes

    def collect(self) -> Iterator[Metric]:
        family = GaugeMetricFamily("assetbridge_library_size", "assets in a library", labels=["library"])
        for name, size in self.sizes.items():
            family.add_metric([name], size)
        yield family


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.shared_folder = os.environ.get(MULTIPROCESS_VARIABLE) or None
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
        self.refusals = Counter(
            "assetbridge_submissions_refused_total",
            "submissions refused before they changed anything: rate_limited (429, at the gate or by the library)",
            ["reason"],
            registry=self.registry,
        )

    def render(self, sizes: dict[str, int]) -> bytes:
        if self.shared_folder is None:
            return generate_latest(self.registry) + generate_latest(_only(LibrarySizes(sizes)))
        scrape = CollectorRegistry()
        MultiProcessCollector(scrape, path=self.shared_folder)  # type: ignore[no-untyped-call]  # every worker's counters, summed
        scrape.register(LibrarySizes(sizes))
        return generate_latest(scrape)


def _only(collector: Collector) -> CollectorRegistry:
    registry = CollectorRegistry()
    registry.register(collector)
    return registry
