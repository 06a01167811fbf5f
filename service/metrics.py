"""Prometheus metrics: the API's requests (prometheus-fastapi-instrumentator) and the
workers' job metrics.

Workers are Celery pool processes without an HTTP port of their own, so each step adds its
figures to Redis (``record_step``, ``record_finished``) and the API's ``/metrics`` exposes
them with live gauges read at scrape time (jobs by state, queue depth): one target covers
every worker, and the counts survive a worker's restart.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, cast

import redis
from fastapi import FastAPI
from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from prometheus_fastapi_instrumentator import Instrumentator

from service.jobs_store import ACTIVE_SET, JobState, redis_client

KEY = "slam:metrics"
# Upper bounds (s) of the step-duration histogram's buckets.
BUCKETS = (0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)


def record_step(client: redis.Redis, stage: str, seconds: float, scans: int) -> None:
    """One committed step of ``stage`` that took ``seconds`` and processed ``scans``."""
    pipe = client.pipeline()
    pipe.hincrbyfloat(KEY, f"step_seconds_sum:{stage}", seconds)
    pipe.hincrby(KEY, f"step_count:{stage}", 1)
    for bound in BUCKETS:
        if seconds <= bound:
            pipe.hincrby(KEY, f"step_bucket:{stage}:{bound}", 1)
    if scans:
        pipe.hincrby(KEY, "scans_total", scans)
        pipe.hincrbyfloat(KEY, "scan_seconds_total", seconds)
    pipe.execute()


def record_finished(client: redis.Redis, state: str) -> None:
    client.hincrby(KEY, f"jobs_finished:{state}", 1)


class JobCollector(Collector):
    """Reads the workers' figures and the live job states from Redis at each scrape."""

    def __init__(self, client: redis.Redis, queue_name: str) -> None:
        self.client = client
        self.queue_name = queue_name

    def collect(self) -> Iterator[Any]:
        raw = cast(dict[str, str], self.client.hgetall(KEY))
        values = {k: float(v) for k, v in raw.items()}
        finished = CounterMetricFamily(
            "slam_jobs_finished", "Jobs that ended, by final state.", labels=["state"]
        )
        for state in (JobState.succeeded, JobState.failed, JobState.canceled):
            finished.add_metric([state.value], values.get(f"jobs_finished:{state.value}", 0.0))
        yield finished
        active = GaugeMetricFamily("slam_jobs", "Jobs not yet ended, by state.", labels=["state"])
        counts = {JobState.queued.value: 0, JobState.running.value: 0}
        ids = cast(set[str], self.client.smembers(ACTIVE_SET))
        pipe = self.client.pipeline()
        for job_id in sorted(ids):
            pipe.hget(f"slam:job:{job_id}", "state")
        for state in pipe.execute():
            name = str(state).strip('"') if state is not None else ""
            if name in counts:
                counts[name] += 1
        for name, count in counts.items():
            active.add_metric([name], count)
        yield active
        depth = GaugeMetricFamily("slam_queue_depth", "Tasks waiting in the broker's queue.")
        depth.add_metric([], float(self.client.llen(self.queue_name)))
        yield depth
        steps = HistogramMetricFamily(
            "slam_step_duration_seconds", "Duration of committed job steps.", labels=["stage"]
        )
        for stage in sorted({k.split(":")[1] for k in values if k.startswith("step_count:")}):
            buckets = [(str(b), values.get(f"step_bucket:{stage}:{b}", 0.0)) for b in BUCKETS]
            buckets.append(("+Inf", values[f"step_count:{stage}"]))
            steps.add_metric([stage], buckets, values.get(f"step_seconds_sum:{stage}", 0.0))
        yield steps
        scans = CounterMetricFamily("slam_scans_processed", "Scans processed by the workers.")
        scans.add_metric([], values.get("scans_total", 0.0))
        yield scans
        scan_s = CounterMetricFamily(
            "slam_scan_seconds", "Seconds workers spent on SLAM steps (scans/s = ratio of rates)."
        )
        scan_s.add_metric([], values.get("scan_seconds_total", 0.0))
        yield scan_s


def instrument(app: FastAPI, redis_url: str, queue_name: str) -> None:
    """Per-route request counts and latencies and the job metrics at ``GET /metrics``, in a
    registry of this app's own (a second app in the same process counts apart)."""
    registry = CollectorRegistry()
    registry.register(JobCollector(redis_client(redis_url, retries=2), queue_name))
    Instrumentator(excluded_handlers=["/metrics"], registry=registry).instrument(app).expose(
        app, include_in_schema=False
    )
