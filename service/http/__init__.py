"""The HTTP service: FastAPI app, device scheduler, response cache, tree store, settings."""
