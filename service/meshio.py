"""Documented entry point ``clbvh.service.meshio.load_triangles``; the input layer lives in
``clbvh.service.input``."""

from .input.meshio import Triangles, load_scene, load_triangles, normalize_format, sniff_format

__all__ = ["Triangles", "load_scene", "load_triangles", "normalize_format", "sniff_format"]
