"""Input: bytes, files and arrays of any supported format -> validated float32 triangles."""
