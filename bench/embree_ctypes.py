"""Embree 4 through ctypes: the build-time baseline and a closest-hit reference.

The ``embreex`` wheel ships ``libembree4`` next to its package (``embreex.libs/``); this
module calls it directly so that the timed region is ``rtcCommitScene`` alone: the buffers
are filled and the geometry committed and attached before the clock starts, and the Python
wrapper's own costs (embreex's TriangleMesh construction) never enter.

Enum values, struct layouts and signatures follow the Embree 4 headers
(``include/embree4/rtcore_{common,device,geometry,scene,ray}.h``):

* ``RTC_GEOMETRY_TYPE_TRIANGLE = 0``; ``RTC_BUFFER_TYPE_INDEX = 0``, ``..._VERTEX = 1``;
  ``RTC_FORMAT_UINT3 = 0x5003``, ``RTC_FORMAT_FLOAT3 = 0x9003``;
  ``RTC_BUILD_QUALITY_MEDIUM = 1`` (the default); ``RTC_SCENE_FLAG_ROBUST = 4``.
* ``RTCRayHit`` = ``RTCRay`` (12 four-byte fields, 48 bytes, 16-byte aligned) followed by
  ``RTCHit`` (Ng xyz, u, v, primID, geomID, instID[1], and ``instPrimID[1]`` when Embree is
  built with instance arrays, as 4.3+ is by default; padded to 16 bytes). Rays are laid out
  here with the larger 96-byte stride so both variants fit.
* ``rtcIntersect1(scene, rayhit, args)``: ``args`` may be NULL in Embree 4 (defaults).

Run as a script for the build times of one mesh: ``python bench/embree_ctypes.py mesh.ply``.
"""

from __future__ import annotations

import ctypes
import glob
import os
import time
from pathlib import Path

import numpy as np

# Embree 4 enum values (see the module docstring for the headers they come from).
RTC_GEOMETRY_TYPE_TRIANGLE = 0
RTC_BUFFER_TYPE_INDEX = 0
RTC_BUFFER_TYPE_VERTEX = 1
RTC_FORMAT_UINT3 = 0x5003
RTC_FORMAT_FLOAT3 = 0x9003
RTC_BUILD_QUALITY_MEDIUM = 1
RTC_SCENE_FLAG_NONE = 0
RTC_SCENE_FLAG_ROBUST = 1 << 2
RTC_DEVICE_PROPERTY_VERSION = 0
RTC_INVALID_GEOMETRY_ID = 0xFFFFFFFF

#: Byte size of one ray record: RTCRay (48) + RTCHit padded to 48.
RAYHIT_STRIDE = 96
#: The ray-hit record as a numpy dtype (offsets from the header layout).
RAYHIT_DTYPE = np.dtype({
    "names": ["org", "tnear", "dir", "time", "tfar", "mask", "id", "flags",
              "Ng", "u", "v", "primID", "geomID", "instID", "instPrimID"],
    "formats": [("<f4", 3), "<f4", ("<f4", 3), "<f4", "<f4", "<u4", "<u4", "<u4",
                ("<f4", 3), "<f4", "<f4", "<u4", "<u4", "<u4", "<u4"],
    "offsets": [0, 12, 16, 28, 32, 36, 40, 44, 48, 60, 64, 68, 72, 76, 80],
    "itemsize": RAYHIT_STRIDE,
})

_void_p = ctypes.c_void_p
_lib: ctypes.CDLL | None = None


def library_path() -> str:
    """The libembree4 that the embreex wheel bundles (or ``$CLBVH_EMBREE_LIB``)."""
    override = os.environ.get("CLBVH_EMBREE_LIB")
    if override:
        return override
    import embreex

    site = Path(embreex.__file__).resolve().parent.parent
    found = sorted(glob.glob(str(site / "embreex.libs" / "libembree4-*.so*")))
    if not found:
        raise FileNotFoundError(f"no libembree4 in {site / 'embreex.libs'}")
    return found[0]


def library() -> ctypes.CDLL:
    """Load libembree4 once and declare the signatures used here."""
    global _lib
    if _lib is not None:
        return _lib
    lib = ctypes.CDLL(library_path())
    u32, size_t = ctypes.c_uint, ctypes.c_size_t
    signatures: dict[str, tuple[object, list[object]]] = {
        "rtcNewDevice": (_void_p, [ctypes.c_char_p]),
        "rtcReleaseDevice": (None, [_void_p]),
        "rtcGetDeviceError": (ctypes.c_int, [_void_p]),
        "rtcGetDeviceProperty": (ctypes.c_ssize_t, [_void_p, ctypes.c_int]),
        "rtcNewScene": (_void_p, [_void_p]),
        "rtcSetSceneBuildQuality": (None, [_void_p, ctypes.c_int]),
        "rtcSetSceneFlags": (None, [_void_p, ctypes.c_int]),
        "rtcCommitScene": (None, [_void_p]),
        "rtcReleaseScene": (None, [_void_p]),
        "rtcNewGeometry": (_void_p, [_void_p, ctypes.c_int]),
        "rtcSetNewGeometryBuffer": (_void_p, [_void_p, ctypes.c_int, u32, ctypes.c_int,
                                              size_t, size_t]),
        "rtcCommitGeometry": (None, [_void_p]),
        "rtcAttachGeometry": (u32, [_void_p, _void_p]),
        "rtcReleaseGeometry": (None, [_void_p]),
        "rtcIntersect1": (None, [_void_p, _void_p, _void_p]),
    }
    for name, (restype, argtypes) in signatures.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes
    # Present from Embree 4.3 on; only used for error messages.
    if hasattr(lib, "rtcGetDeviceLastErrorMessage"):
        lib.rtcGetDeviceLastErrorMessage.restype = ctypes.c_char_p
        lib.rtcGetDeviceLastErrorMessage.argtypes = [_void_p]
    _lib = lib
    return lib


def _check(lib: ctypes.CDLL, device: int, what: str) -> None:
    code = lib.rtcGetDeviceError(device)
    if code:
        message = b""
        if hasattr(lib, "rtcGetDeviceLastErrorMessage"):
            message = lib.rtcGetDeviceLastErrorMessage(device) or b""
        raise RuntimeError(f"Embree error {code} in {what}: {message.decode(errors='replace')}")


def new_device(threads: int = 2) -> int:
    """An Embree device limited to ``threads`` build/render threads."""
    lib = library()
    device = lib.rtcNewDevice(f"threads={int(threads)}".encode())
    if not device:
        raise RuntimeError("rtcNewDevice failed")
    return device


def version(device: int) -> int:
    """``RTC_DEVICE_PROPERTY_VERSION``, e.g. 40400 for 4.4.0."""
    return int(library().rtcGetDeviceProperty(device, RTC_DEVICE_PROPERTY_VERSION))


def _scene(device: int, vertices: np.ndarray, faces: np.ndarray, flags: int) -> int:
    """A scene with one triangle geometry, everything prepared except rtcCommitScene."""
    lib = library()
    v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1, 3)
    if f.size and int(f.max()) >= v.shape[0]:
        raise ValueError("a face refers to a vertex that does not exist")
    scene = lib.rtcNewScene(device)
    lib.rtcSetSceneBuildQuality(scene, RTC_BUILD_QUALITY_MEDIUM)
    lib.rtcSetSceneFlags(scene, flags)
    geometry = lib.rtcNewGeometry(device, RTC_GEOMETRY_TYPE_TRIANGLE)
    # Embree allocates (and pads) the buffers; we copy the arrays in.
    vbuf = lib.rtcSetNewGeometryBuffer(geometry, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3,
                                       12, v.shape[0])
    ibuf = lib.rtcSetNewGeometryBuffer(geometry, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3,
                                       12, f.shape[0])
    _check(lib, device, "rtcSetNewGeometryBuffer")
    ctypes.memmove(vbuf, v.ctypes.data, v.nbytes)
    ctypes.memmove(ibuf, f.ctypes.data, f.nbytes)
    lib.rtcCommitGeometry(geometry)
    lib.rtcAttachGeometry(scene, geometry)
    lib.rtcReleaseGeometry(geometry)  # the scene holds the reference now
    _check(lib, device, "geometry setup")
    return scene


def embree_build_seconds(vertices: np.ndarray, faces: np.ndarray, repeats: int = 3,
                         threads: int = 2) -> list[float]:
    """Wall-clock seconds of ``rtcCommitScene`` (default build quality), one per repeat.

    Each repeat builds a fresh scene on one device; the first one also pays for starting
    Embree's thread pool.
    """
    lib = library()
    device = new_device(threads)
    seconds: list[float] = []
    try:
        for _ in range(repeats):
            scene = _scene(device, vertices, faces, RTC_SCENE_FLAG_NONE)
            start = time.perf_counter()
            lib.rtcCommitScene(scene)
            seconds.append(time.perf_counter() - start)
            _check(lib, device, "rtcCommitScene")
            lib.rtcReleaseScene(scene)
    finally:
        lib.rtcReleaseDevice(device)
    return seconds


def embree_closest_hit(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray,
                       directions: np.ndarray, threads: int = 2, robust: bool = True,
                       t_max: float = np.inf) -> dict[str, np.ndarray]:
    """Closest hit of each ray with ``rtcIntersect1``: ``t`` (float64, inf for a miss) and
    ``prim`` (int32 face index, -1 for a miss), the keys of ``clbvh.client.intersect``.

    ``robust`` sets ``RTC_SCENE_FLAG_ROBUST`` (no accuracy-reducing shortcuts). Embree
    accepts hits with ``tnear <= t <= tfar``; here ``tnear = 0``.
    """
    lib = library()
    o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float32).reshape(-1, 3)
    n = o.shape[0]
    # 16-byte aligned records (RTC_ALIGN(16)): over-allocate and slice.
    raw = np.zeros(n * RAYHIT_STRIDE + 64, dtype=np.uint8)
    shift = (-raw.ctypes.data) % 64
    rays = raw[shift:shift + n * RAYHIT_STRIDE].view(RAYHIT_DTYPE)
    rays["org"], rays["dir"] = o, d
    rays["tnear"], rays["tfar"], rays["time"] = 0.0, t_max, 0.0
    rays["mask"], rays["flags"] = 0xFFFFFFFF, 0
    rays["geomID"] = rays["primID"] = rays["instID"] = RTC_INVALID_GEOMETRY_ID

    device = new_device(threads)
    try:
        scene = _scene(device, vertices, faces,
                       RTC_SCENE_FLAG_ROBUST if robust else RTC_SCENE_FLAG_NONE)
        lib.rtcCommitScene(scene)
        _check(lib, device, "rtcCommitScene")
        base = rays.ctypes.data
        intersect = lib.rtcIntersect1
        for i in range(n):
            intersect(scene, base + i * RAYHIT_STRIDE, None)
        _check(lib, device, "rtcIntersect1")
        lib.rtcReleaseScene(scene)
    finally:
        lib.rtcReleaseDevice(device)
    hit = rays["geomID"] != RTC_INVALID_GEOMETRY_ID
    return {
        "t": np.where(hit, rays["tfar"].astype(np.float64), np.inf),
        "prim": np.where(hit, rays["primID"].astype(np.int64), -1).astype(np.int32),
    }


def main(argv: list[str] | None = None) -> None:
    import argparse

    import trimesh

    parser = argparse.ArgumentParser(description="Embree 4 rtcCommitScene times")
    parser.add_argument("mesh", nargs="+")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    for path in args.mesh:
        mesh = trimesh.load(path, force="mesh")
        times = embree_build_seconds(mesh.vertices, mesh.faces, args.repeats, args.threads)
        print(f"{Path(path).name}: {len(mesh.faces)} triangles, {args.threads} threads, "
              f"rtcCommitScene " + ", ".join(f"{t:.3f}" for t in times) + " s")


if __name__ == "__main__":
    main()
