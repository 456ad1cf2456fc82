"""Fuzz targets of the parsers a client can reach (``python -m tests.fuzz --help``)."""
