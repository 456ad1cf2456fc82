# clbvh service image: the engine on PoCL's CPU devices behind uvicorn.
#
# Build from the repository root (the package's source tree is the build context):
#   docker build -f docker/Dockerfile -t clbvh .
# PoCL comes from the pocl-binary-distribution wheel (a dependency of the "service"
# extra), so no system OpenCL or LLVM is needed; but PoCL links every kernel with the
# system linker against libgcc_s and libc, which a slim image lacks (service/engine/
# preflight.py checks for them). tests/test_image.py builds this image's file system
# without Docker: it reads the base image's Debian release and the apt packages from here.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# ld (binutils); libgcc_s.so and crtbegin.o, by which clang finds it (libgcc-12-dev);
# libc.so (libc6-dev). Without any one of them the first kernel link aborts.
RUN apt-get update \
    && apt-get install -y --no-install-recommends binutils libgcc-12-dev libc6-dev \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY pyproject.toml README.md ./
COPY service ./service
COPY client ./client
COPY kernels ./kernels
# Installed the way the README does it: the package with its service extra.
RUN pip install '.[service]' \
    && rm -rf /src/build /src/*.egg-info

# An unprivileged user; PoCL keeps its kernel cache in $HOME/.cache/pocl.
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin clbvh
USER clbvh
WORKDIR /home/clbvh

EXPOSE 8000

# No curl in slim images: probe /health with the Python that is there anyway.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4).status == 200 else 1)"]

# Settings not given here come from CLBVH_* variables (service/settings.py).
CMD ["clbvh", "serve", "--host", "0.0.0.0", "--port", "8000"]
