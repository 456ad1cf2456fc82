"""The connection guards (``connections.py``) for ``clbvh serve --workers N``: uvicorn's
worker processes import their protocol by name, so it is built here from the ``CLBVH_*``
environment the parent set. Its refusals are not in that worker's ``/metrics`` (the class
exists before the worker's app does); their answers are the same."""

from __future__ import annotations

from .connections import guarded_protocol
from .settings import Settings

GuardedProtocol = guarded_protocol(Settings())
