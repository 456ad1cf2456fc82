"""clbvh client library: build BVHs on a clbvh service and use them locally.

Needs httpx and numpy only; it never imports ``clbvh.service``, pyopencl or trimesh (trimesh
meshes are accepted by duck typing: anything with ``.vertices`` and ``.faces``).

>>> from clbvh.client import Client  # doctest: +SKIP
>>> with Client("http://127.0.0.1:8000") as client:  # doctest: +SKIP
...     bvh = client.build("bunny.ply", max_leaf_size=4)
...     bvh.save("bunny.clbvh")
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: Public name -> submodule. Imported on first use, so that the service, which needs only
#: the host allocator and the wire format, does not pay for httpx at start-up.
_EXPORTS = {
    "RetryPolicy": "_base", "AsyncClient": "aio", "BVH": "bvh", "InstancedBVH": "instanced",
    "Client": "sync", "decode": "wire", "encode": "wire",
    **{name: "errors" for name in (
        "ClbvhClientError", "FormatError", "MeshInputError", "MeshRejected", "OptionRejected",
        "PayloadTooLarge", "RequestTimeout", "ServiceBusy", "ServiceError", "TransportError",
        "TreeNotFound", "Unauthorized")},
}

if TYPE_CHECKING:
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
        RequestTimeout,
        ServiceBusy,
        ServiceError,
        TransportError,
        TreeNotFound,
        Unauthorized,
    )
    from .instanced import InstancedBVH
    from .sync import Client
    from .wire import decode, encode


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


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
    "RequestTimeout",
    "RetryPolicy",
    "ServiceBusy",
    "ServiceError",
    "TransportError",
    "TreeNotFound",
    "Unauthorized",
    "decode",
    "encode",
]
