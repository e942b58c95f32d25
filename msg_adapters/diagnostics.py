"""Status dictionaries -> diagnostic_msgs/DiagnosticArray."""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {"ok": 0, "warn": 1, "error": 2, "stale": 3}


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def make_diagnostic_status(name: str, level: str | int = "ok", message: str = "", hardware_id: str = "",
                           values: Mapping[str, Any] | None = None) -> DiagnosticStatus:
    """One DiagnosticStatus.

    Args:
        level: "ok" | "warn" | "error" | "stale" or the numeric level 0-3.
        values: key -> value; floats are written with 4 significant digits, None as "", bools as true/false.

    Raises:
        ValueError: unknown level.
    """
    lvl = LEVELS.get(level.lower()) if isinstance(level, str) else int(level)
    if lvl not in LEVELS.values():
        raise ValueError(f"unknown diagnostic level {level!r} (use one of {', '.join(LEVELS)} or 0-3)")
    status = DiagnosticStatus(level=bytes([lvl]), name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=str(k), value=_text(v)) for k, v in (values or {}).items()]
    return status


def make_diagnostic_array(statuses: Sequence[Mapping[str, Any]], stamp: Time | None = None) -> DiagnosticArray:
    """Status dicts -> DiagnosticArray stamped `stamp` (the publishing time).

    Each dict holds the keyword arguments of `make_diagnostic_status`: name (required), level, message,
    hardware_id, values.
    """
    out = DiagnosticArray()
    if stamp is not None:
        out.header.stamp = stamp
    out.status = [make_diagnostic_status(**s) for s in statuses]
    return out
