"""Evaluating a trained hierarchy (`hmt evaluate`): offline scores on held-out laps, the fitted handover,
closed-loop laps on the simulator, and the report."""
from __future__ import annotations

from .core import evaluate, format_summary, offline_metrics, quality_bar, set_handover, test_laps, val_laps

__all__ = ["evaluate", "format_summary", "offline_metrics", "quality_bar", "set_handover", "test_laps", "val_laps"]
