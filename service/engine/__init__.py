"""The engine: validated triangles in, a BVH with its statistics out (no HTTP, no client).

``from clbvh.service.engine import build, build_batch`` is the entry point; the names are
loaded on first use so that importing a light module of the engine (``errors``,
``options``) does not start OpenCL.
"""

from __future__ import annotations

import importlib
from typing import Any

_API = ("build", "build_batch", "finish_statistics", "as_triangle_array", "batchable",
        "on_host", "BATCH_MAX_TRIANGLES", "BATCH_TOTAL_TRIANGLES")

__all__ = list(_API)


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(importlib.import_module(".api", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
