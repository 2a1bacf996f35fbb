# One image for every service of deploy/compose.yaml (cloud, edge, dashboard): the package and its
# console scripts (selfdreamer-cloud, selfdreamer-edge, selfdreamer-launch) on PATH.
#   docker build -f deploy/Dockerfile -t selfdreamer:latest .      (from the repository root)
FROM python:3.11-slim

# Headless MuJoCo rendering with MUJOCO_GL=egl: the GLVND loaders (libegl1, libgl1, libglvnd0) and
# Mesa's EGL vendor library with its software rasteriser (libegl-mesa0, libgl1-mesa-dri), so the
# edges render on a CPU-only host. A host GPU needs only the NVIDIA container toolkit on top.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libglvnd0 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*

ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The CPU build of PyTorch first, from PyTorch's own index: a bare `torch` from PyPI is the CUDA
# build (several GB). For a CUDA image use --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"

WORKDIR /opt/selfdreamer
# Metadata first so that the dependency layer is cached while only the code changes.
COPY pyproject.toml setup.py README.md ./
COPY protocol ./protocol
COPY common ./common
COPY edge ./edge
COPY cloud ./cloud
COPY deploy ./deploy
COPY benchmarks ./benchmarks
RUN pip install .

# The logdir is the one mount (compose binds it). The image runs as root because a bind-mounted host
# folder is often owned by root; to run unprivileged add `user: "1000:1000"` to the services and
# give that user the host folder.
RUN mkdir -p /logdir
WORKDIR /logdir
VOLUME ["/logdir"]
EXPOSE 7447 8080
CMD ["selfdreamer-launch", "--help"]
