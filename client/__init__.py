"""clbvh client library: build BVHs on a clbvh service and use them locally.

Needs httpx and numpy only; it never imports ``clbvh.service``, pyopencl or trimesh (trimesh
meshes are accepted by duck typing: anything with ``.vertices`` and ``.faces``).

>>> from clbvh.client import Client  # doctest: +SKIP
>>> with Client("http://127.0.0.1:8000") as client:  # doctest: +SKIP
...     bvh = client.build("bunny.ply", max_leaf_size=4)
...     bvh.save("bunny.clbvh")
"""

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
