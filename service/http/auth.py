"""API keys: every ``/v1`` request needs ``Authorization: Bearer <key>`` when keys are set."""

from __future__ import annotations

import hmac

from fastapi import Request

from .errors import Unauthorized
from .state import service_state


async def require_key(request: Request) -> None:
    """A route dependency: refuse (401) a request without one of the configured keys."""
    keys = service_state(request).settings.keys
    if not keys:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    token = token.strip()
    # Compare against every key (no early exit) so timing does not tell which matched.
    matches = [hmac.compare_digest(token.encode(), key.encode()) for key in keys]
    if scheme.lower() != "bearer" or not token or not any(matches):
        raise Unauthorized("a valid API key is required: Authorization: Bearer <key>")
