# vipose tracking service, CPU image (also runs vipose-replay / vipose-synth / vipose-pose).
#
# Build from the repository root (the context is the whole repo; what is left out
# is in docker/Dockerfile.dockerignore, which BuildKit reads for this Dockerfile):
#   docker build -f docker/Dockerfile -t vipose:cpu .
# Run (the service joins a Zenoh router; see docker/compose.yaml for the full set):
#   docker run --rm -v vipose-state:/var/lib/vipose vipose:cpu \
#       --mode client --connect tcp/<router-host>:7447
#
# NOT BUILT OR RUN: written on machines without a Docker engine (see docker/README.md).
#
# ---------------------------------------------------------------------------
# GPU variant (not provided as a file; the changes, in order):
#   FROM nvidia/cuda:12.6.3-cudnn-runtime-ubuntu24.04   (a CUDA runtime base; install
#        python3.11 + python3.11-venv from deadsnakes or use the distro's python3)
#   RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126
#        (the CUDA wheel matching the base image's CUDA major version)
#   run with `docker run --gpus all ...` (compose: deploy.resources.reservations.devices).
# Rendering stays headless EGL: Mesa's llvmpipe works unchanged (same apt packages,
# PYOPENGL_PLATFORM=egl). To render on the GPU instead, let the NVIDIA container
# toolkit mount its EGL driver: ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
# (then libEGL picks NVIDIA's vendor library through glvnd).
# ---------------------------------------------------------------------------

FROM python:3.11-slim

# Headless EGL rendering with Mesa's software rasteriser (llvmpipe): no GPU, no
# display. libgl1 + libglib2.0-0 are what opencv-python-headless and PyOpenGL load.
# On trixie-based tags apt resolves libglib2.0-0 to libglib2.0-0t64 by itself.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1

# torch first, from PyTorch's CPU index: PyPI's default Linux torch wheel depends on
# the CUDA libraries (nvidia-* wheels, several GB) that a CPU image never uses. The
# project asks for torch>=2.2, which this satisfies, so the next step keeps it.
# Own layer: it is the largest and changes least.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

# The project, non-editable, with the service, its ONNX Runtime (onnx) and the
# recordings (replay, synth).
COPY . /src
RUN pip install "/src[service,onnx,replay]" && rm -rf /src

# Non-root: the service needs no privileges (it only dials out to Zenoh and
# writes its state directory).
RUN useradd --system --uid 10001 --create-home --home-dir /home/vipose vipose \
    && mkdir -p /var/lib/vipose /data \
    && chown vipose:vipose /var/lib/vipose /data
USER vipose
WORKDIR /home/vipose

# pyrender / PyOpenGL: EGL, never GLX (no X server) or OSMesa (leaks per render).
# The service's default state dir is $XDG_STATE_HOME/vipose/<instance>.
ENV PYOPENGL_PLATFORM=egl \
    XDG_STATE_HOME=/var/lib/vipose

# Registered objects, meshes and last poses survive a container restart here.
VOLUME ["/var/lib/vipose"]

ENTRYPOINT ["vipose-service", "start"]
CMD []
