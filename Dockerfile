# The VINN motion service: gRPC on 50051, REST on 8000, the shipped models inside.
#
#   docker build -t vinn .                      # or: buildah bud --isolation chroot -t vinn .
#   docker run -p 127.0.0.1:50051:50051 -p 127.0.0.1:8000:8000 vinn
#
# BASE_IMAGE: any image with Python 3.11 and its venv module (tests/test_image.py builds
# from a Debian base made with debootstrap). Pin the default by digest where you build:
# `docker buildx imagetools inspect python:3.11-slim-bookworm` gives it (no registry is
# reachable from where this file was written, so it names the tag).
# TORCH_PIP_ARGS: where pip finds torch==2.13.0's CPU build (default PyTorch's CPU index;
# offline: --find-links /a/wheel/dir with that directory mounted into the build).
ARG BASE_IMAGE=python:3.11-slim-bookworm
ARG TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"

# ---------------------------------------------------------------- build: a venv, warmed
FROM ${BASE_IMAGE} AS build
ARG TORCH_PIP_ARGS
ENV PYTHONDONTWRITEBYTECODE=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python3 -m venv /opt/vinn
# CPU PyTorch first, from where TORCH_PIP_ARGS says, so that no CUDA build is pulled in
RUN /opt/vinn/bin/pip install ${TORCH_PIP_ARGS} torch==2.13.0
COPY deploy/constraints.txt /tmp/constraints.txt
COPY pyproject.toml README.md /src/
COPY vinn /src/vinn
COPY protos /src/protos
# not editable: the package (weights included) lives in the venv alone, pinned by the
# constraints file (`make constraints` writes it from a clean install)
RUN /opt/vinn/bin/pip install --constraint /tmp/constraints.txt '/src[usd]' && rm -rf /src
# compile the tick's kernels into the image's cache, from the installed package (the
# path the server imports, which numba's cache index is keyed on), outside any source tree
ENV NUMBA_CACHE_DIR=/opt/vinn/numba-cache
WORKDIR /
RUN /opt/vinn/bin/python -c "from vinn.nets.checkpoint import load_checkpoint, shipped_models; \
from vinn.runtime.controller import warm_up; assert shipped_models(), 'no weights'; \
[warm_up(load_checkpoint(m)) for m in shipped_models()]" \
 && chmod -R a+rX /opt/vinn

# ---------------------------------------------------------------- run: the venv only
FROM ${BASE_IMAGE}
COPY --from=build /opt/vinn /opt/vinn
RUN useradd --uid 10001 --user-group --no-create-home --home-dir /nonexistent vinn 2>/dev/null \
 || (groupadd -g 10001 vinn && useradd -u 10001 -g 10001 -M -d /nonexistent vinn)
# a container listens on all its interfaces (the service's own default is loopback); the
# ports and every other setting come from VINN_* variables (flags would override them).
# With a read-only or another user's cache, numba copies it to a scratch dir (vinn/__init__.py).
ENV PATH=/opt/vinn/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/opt/vinn/numba-cache VINN_HOST=0.0.0.0 VINN_GRPC_PORT=50051 VINN_HTTP_PORT=8000
USER 10001
WORKDIR /tmp
EXPOSE 50051 8000
# the probe follows VINN_HTTP_PORT, as the server does
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD python -c "import os,urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('VINN_HTTP_PORT', '8000')).status != 200)"
# SIGTERM drains: readiness off, new sessions refused, live streams end after the grace;
# before it serves, SIGTERM ends the start at once (vinn/tools/cli.py installs that first)
STOPSIGNAL SIGTERM
CMD ["vinn", "serve"]
