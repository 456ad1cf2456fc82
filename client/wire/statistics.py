"""The statistics section: one JSON object, UTF-8, strict RFC 8259 (no NaN or Infinity)."""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np

from ..errors import FormatError


def _json_default(value: object) -> object:
    """Let numpy scalars and arrays in the statistics serialise as plain JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"statistics value of type {type(value).__name__} is not JSON")


def encode_stats(stats: Mapping[str, object] | None) -> bytes:
    """Statistics as strict (RFC 8259) UTF-8 JSON: NaN/inf are refused, not written."""
    try:
        text = json.dumps(
            dict(stats or {}), ensure_ascii=False, allow_nan=False,
            separators=(",", ":"), default=_json_default,
        )
    except (TypeError, ValueError) as exc:
        raise FormatError(f"statistics are not strict JSON: {exc}") from exc
    return text.encode("utf-8")


def _refuse_constant(name: str) -> object:
    raise ValueError(f"{name} is not a JSON value (RFC 8259 has no NaN or Infinity)")


def decode_stats(raw: memoryview) -> dict[str, object]:
    """The statistics section as a dict: strict UTF-8 JSON, an object at the top."""
    try:
        stats = json.loads(bytes(raw).decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise FormatError(f"statistics are not UTF-8 JSON: {exc}") from exc
    if not isinstance(stats, dict):
        raise FormatError(f"statistics must be a JSON object, not {type(stats).__name__}")
    return stats
