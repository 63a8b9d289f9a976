"""The file server's Prometheus metrics (counts only: no PHI, no ids)."""

from __future__ import annotations

from typing import Any

from prometheus_client import CollectorRegistry, Gauge, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

CONTENT_TYPE = CONTENT_TYPE_LATEST

#: Metric name -> (ingest stats key, help).
_COUNTERS = {
    "telemed_frames_received_live_total": ("frames_live", "frames complete within the deadline"),
    "telemed_frames_received_late_total": ("frames_late", "frames complete after the deadline"),
    "telemed_frames_uploaded_total": ("frames_uploaded", "frames uploaded from robots' spools"),
    "telemed_frames_lost_total": ("frames_lost", "live frames never completed (open sessions)"),
    "telemed_packets_repaired_total": ("packets_repaired", "packets rebuilt by FEC or RTX"),
    "telemed_frames_stored_total": ("units_stored", "units made durable"),
    "telemed_frames_duplicate_total": ("units_duplicate", "units received again, stored once"),
    "telemed_frames_refused_total": ("units_refused", "units the server could not store"),
    "telemed_stored_bytes_total": ("bytes_stored", "plaintext bytes made durable"),
    "telemed_segments_total": ("segments", "segments sealed"),
    "telemed_storage_retries_total": ("storage_retries", "seals retried after a storage error"),
    "telemed_live_viewers": ("live_viewers", "live views open now (viewer x stream)"),
    "telemed_live_subscriptions_total": ("live_subscriptions", "live views opened"),
    "telemed_live_units_relayed_total": ("live_units_relayed", "units sent to live viewers"),
    "telemed_live_units_dropped_total": ("live_units_dropped", "units slow viewers skipped"),
    "telemed_live_skips_total": ("live_skips", "times a live viewer fell behind"),
    "telemed_live_key_requests_total": ("live_key_requests", "key units asked for viewers"),
    "telemed_live_refused_total": ("live_refused", "live views refused"),
    "telemed_live_cut_off_total": ("live_cut_off", "live views ended by lost access"),
}


def render(stats: dict[str, Any], free_bytes: int | None) -> bytes:
    """The exposition text of one scrape."""
    registry = CollectorRegistry()
    for name, (key, text) in _COUNTERS.items():
        Gauge(name, text, registry=registry).set(float(stats.get(key, 0)))
    Gauge("telemed_visits", "visits being ingested", registry=registry).set(stats["visits"])
    Gauge("telemed_sessions", "open media sessions", registry=registry).set(stats["sessions"])
    if free_bytes is not None:
        Gauge("telemed_storage_free_bytes", "free bytes on the volume", registry=registry).set(
            free_bytes
        )
    return generate_latest(registry)
