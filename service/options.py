"""Documented entry point ``clbvh.service.options.BuildOptions``; it lives in the engine."""

from .engine.options import BuildOptions, resolve_options

__all__ = ["BuildOptions", "resolve_options"]
