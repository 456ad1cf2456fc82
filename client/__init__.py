"""clbvh client library: build BVHs on a clbvh service and use them locally.

Needs httpx and numpy only; it never imports ``clbvh.service``, pyopencl or trimesh (trimesh
meshes are accepted by duck typing: anything with ``.vertices`` and ``.faces``).

>>> from clbvh.client import Client  # doctest: +SKIP
>>> with Client("http://127.0.0.1:8000") as client:  # doctest: +SKIP
...     bvh = client.build("bunny.ply", max_leaf_size=4)
...     bvh.save("bunny.clbvh")

The names below are imported on first use, so that ``clbvh.client.memory`` (the host
allocator the engine shares) and ``clbvh.client.protocol`` load without httpx or the wire
format.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover - what the lazy names resolve to
    from ._base import RetryPolicy
    from .aio import AsyncClient
    from .bvh import BVH
    from .errors import (
        ClbvhClientError,
        FormatError,
        MeshInputError,
        MeshRejected,
        OptionRejected,
        PayloadTooLarge,
        ProxyError,
        RequestTimeout,
        ServiceBusy,
        ServiceError,
        TransportError,
        TreeNotFound,
        Unauthorized,
    )
    from .instanced import InstancedBVH
    from .sync import Client
    from .wide import WideBVH
    from .wire import decode, encode

#: Public name -> the submodule that defines it.
_EXPORTS = {
    "BVH": "bvh",
    "AsyncClient": "aio",
    "ClbvhClientError": "errors",
    "Client": "sync",
    "FormatError": "errors",
    "InstancedBVH": "instanced",
    "MeshInputError": "errors",
    "MeshRejected": "errors",
    "OptionRejected": "errors",
    "PayloadTooLarge": "errors",
    "ProxyError": "errors",
    "RequestTimeout": "errors",
    "RetryPolicy": "_base",
    "ServiceBusy": "errors",
    "ServiceError": "errors",
    "TransportError": "errors",
    "TreeNotFound": "errors",
    "Unauthorized": "errors",
    "WideBVH": "wide",
    "decode": "wire",
    "encode": "wire",
}

__all__ = [
    "BVH",
    "AsyncClient",
    "ClbvhClientError",
    "Client",
    "FormatError",
    "InstancedBVH",
    "MeshInputError",
    "MeshRejected",
    "OptionRejected",
    "PayloadTooLarge",
    "ProxyError",
    "RequestTimeout",
    "RetryPolicy",
    "ServiceBusy",
    "ServiceError",
    "TransportError",
    "TreeNotFound",
    "Unauthorized",
    "WideBVH",
    "decode",
    "encode",
]


assert set(__all__) == set(_EXPORTS)


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # resolved once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
