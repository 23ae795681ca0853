"""Durable storage of jobs, points, poses, events, results, models and the audit log."""

from service.store.store import IdempotencyConflict, Store

__all__ = ["IdempotencyConflict", "Store"]
