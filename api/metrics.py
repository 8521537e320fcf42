"""Prometheus metrics, one registry per app (so several apps in one process never clash).

- `tuner_http_requests_total{method, route, status}`
- `tuner_http_request_duration_seconds{method, route}` (histogram)
- `tuner_jobs{state}`: jobs per state, read from the store at scrape time
- `tuner_simulations_total{outcome}`: `/v1/simulate` runs (ok, invalid, error)
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

log = logging.getLogger("api")

CONTENT_TYPE = CONTENT_TYPE_LATEST

_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class _JobsCollector(Collector):
    def __init__(self, counts: Callable[[], Mapping[str, int]], states: tuple[str, ...]) -> None:
        self._counts = counts
        self._states = states

    def collect(self) -> Iterator[GaugeMetricFamily]:
        family = GaugeMetricFamily("tuner_jobs", "Jobs in the store per state", labels=["state"])
        try:
            counts = dict(self._counts())
        except Exception as exc:  # a scrape must not fail because the database is down
            log.warning("job counts unavailable for /metrics: %s", exc)
            return
        for state in dict.fromkeys((*self._states, *counts)):
            family.add_metric([str(state)], float(counts.get(state, 0)))
        yield family


class Metrics:
    def __init__(self, counts: Callable[[], Mapping[str, int]], states: tuple[str, ...]) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        self.requests = Counter(
            "tuner_http_requests",
            "HTTP requests handled",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "tuner_http_request_duration_seconds",
            "HTTP request latency",
            ["method", "route"],
            buckets=_BUCKETS,
            registry=self.registry,
        )
        self.simulations = Counter(
            "tuner_simulations",
            "Synchronous simulations run by /v1/simulate",
            ["outcome"],
            registry=self.registry,
        )
        self.registry.register(_JobsCollector(counts, states))

    def observe_request(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(seconds)

    def render(self) -> bytes:
        return generate_latest(self.registry)
