"""The node arrays a build returns, and the buffers the download kernels write them through.

On a device that computes on the host's memory (``Device.host_cores``) each buffer wraps
its host array itself (``USE_HOST_PTR``; PoCL computes on that memory, no hidden copy:
tests/test_download.py checks it), so the compaction kernels (``kernels/download.cl``) write
the returned arrays and nothing is copied afterwards. Elsewhere the kernels write device
buffers and :meth:`NodeOutputs.copy_home` downloads them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyopencl as cl
from clbvh.client.memory import host_array

if TYPE_CHECKING:
    from .builder import DeviceBuild

_F32 = np.float32
_I32 = np.int32


class NodeOutputs:
    """``node_min``/``node_max`` (N, 3) float32, ``left``/``right``/``first``/``count``
    (N,) int32 and, ``with_depth``, ``depth``: host arrays, and ``buffers`` by the download
    kernels' argument names (``out_min``, ...)."""

    def __init__(self, build: DeviceBuild, n_nodes: int, with_depth: bool) -> None:
        self.n_nodes = n_nodes
        self.node_min = host_array((n_nodes, 3), _F32)
        self.node_max = host_array((n_nodes, 3), _F32)
        self.left, self.right = host_array((n_nodes,), _I32), host_array((n_nodes,), _I32)
        self.first, self.count = host_array((n_nodes,), _I32), host_array((n_nodes,), _I32)
        self.depth = host_array((n_nodes,), _I32) if with_depth else None
        self.arrays = {"out_min": self.node_min, "out_max": self.node_max,
                       "out_left": self.left, "out_right": self.right,
                       "out_first": self.first, "out_count": self.count}
        if self.depth is not None:
            self.arrays["out_depth"] = self.depth
        self.nbytes = sum(array.nbytes for array in self.arrays.values())
        self._copied = not build.host_memory
        if build.host_memory:
            self.buffers = {name: build.wrap(array) for name, array in self.arrays.items()}
        else:
            self.buffers = {name: build.buffer(array.nbytes)
                            for name, array in self.arrays.items()}
        if self.depth is None:  # pack_subtrees' depth argument, unused without depths
            self.buffers["out_depth"] = build.buffer(16)

    def copy_home(self, queue: cl.CommandQueue) -> None:
        """Enqueue the downloads of device-side buffers (nothing on the host's memory)."""
        if self._copied:
            for name, array in self.arrays.items():
                cl.enqueue_copy(queue, array, self.buffers[name], is_blocking=False)
