"""clbvh client library: httpx + numpy only; never imports clbvh.service.

This first stage holds the wire format and ``BVH``; the HTTP clients follow.
"""

from .bvh import BVH
from .errors import ClbvhClientError, FormatError
from .wire import decode, encode

__all__ = ["BVH", "ClbvhClientError", "FormatError", "decode", "encode"]
