"""clbvh client library: httpx + numpy only; never imports clbvh.service."""
