"""clbvh engine, command line and HTTP service."""
