# syntax=docker/dockerfile:1
# One image for every service of deploy/compose.yaml (cloud, edge, dashboard): the package and its
# console scripts (selfdreamer-cloud, selfdreamer-edge, selfdreamer-launch) on PATH, run by the
# unprivileged user `selfdreamer` (uid 1000).
#   docker build -f deploy/Dockerfile -t selfdreamer:latest .      (from the repository root)
# Layers from the least to the most often changed: system libraries, then the dependencies (only
# pyproject.toml, setup.py and requirements.lock are copied before they are installed, so a change
# of the code reuses that layer), then the code. .dockerignore keeps .venv, runs/ and .git out.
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

# The dependencies, at the versions of requirements.lock: the CPU build of PyTorch from PyTorch's
# own index (a bare `torch` from PyPI is the CUDA build, several GB), the rest from PyPI. For a CUDA
# image use --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 (and give the cloud the
# GPU: `gpus: all` in a compose override file, SD_DEVICE=cuda).
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
WORKDIR /opt/selfdreamer
COPY pyproject.toml setup.py requirements.lock ./
RUN grep -v '^torch==' requirements.lock > /tmp/constraints.txt \
 && python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep=chr(10))" \
      > /tmp/requirements.txt \
 && pip install "torch==${TORCH_VERSION}" -r /tmp/requirements.txt -c /tmp/constraints.txt \
      --index-url "${TORCH_INDEX}" --extra-index-url https://pypi.org/simple \
 && rm /tmp/constraints.txt /tmp/requirements.txt

# The code, and the project itself without touching the dependencies.
COPY README.md LICENSE ./
COPY protocol ./protocol
COPY common ./common
COPY edge ./edge
COPY cloud ./cloud
COPY deploy ./deploy
COPY benchmarks ./benchmarks
RUN pip install --no-deps .

# The entrypoint runs the service's command. For the edge replicas of compose.yaml it first gives
# each one a stable identity: Docker has no replica index, and a container's host name is its id,
# which `docker compose down` forgets. An edge started with an empty --edge-id (and no --secure)
# takes the lowest free slot N of its --outbox's folder (a lock on FOLDER/.edge-N.lock, held while it
# runs) and runs as edge-N with seed N and outbox FOLDER/edge-N: the launcher's names and seeds, and
# after `down` and `up` the same unsent chunks (FOLDER is the named volume `outbox`).
COPY <<'EOF' /usr/local/bin/selfdreamer-entrypoint
#!/bin/sh
set -u
[ "${1:-}" = selfdreamer-edge ] || exec "$@"
id=given outbox= secure= prev=
for arg in "$@"; do
  case $prev in --edge-id) id=$arg ;; --outbox) outbox=$arg ;; --secure) secure=$arg ;; esac
  case $arg in --edge-id=*) id=${arg#*=} ;; --outbox=*) outbox=${arg#*=} ;; --secure=*) secure=${arg#*=} ;; esac
  prev=$arg
done
[ -z "$id" ] && [ -z "$secure" ] && [ -n "$outbox" ] && command -v flock >/dev/null 2>&1 || exec "$@"
folder=$(dirname -- "$outbox")
mkdir -p -- "$folder" 2>/dev/null
if [ -d "$folder" ] && [ -w "$folder" ]; then
  n=1
  while [ "$n" -le 999 ]; do
    exec 9>>"$folder/.edge-$n.lock"
    flock -n 9
    case $? in
      0) echo "selfdreamer-entrypoint: $(uname -n) is edge-$n (seed $n, outbox $folder/edge-$n)" >&2
         exec "$@" --edge-id "edge-$n" --seed "$n" --outbox "$folder/edge-$n" ;;
      1) n=$((n + 1)) ;;
      *) break ;;
    esac
  done
  exec 9>&-
fi
echo "selfdreamer-entrypoint: no edge slot in $folder; the edge id comes from the host name" >&2
exec "$@"
EOF
RUN chmod 755 /usr/local/bin/selfdreamer-entrypoint \
 && useradd --uid 1000 --user-group --create-home --shell /bin/sh selfdreamer \
 && mkdir -p /logdir /outbox \
 && chown selfdreamer:selfdreamer /logdir /outbox

# The logdir is compose's bind mount: the host folder must be writable by uid 1000 (create it before
# `up`: Docker makes a missing one owned by root). /outbox is compose's named volume `outbox`, which
# starts as a copy of this folder (owned by selfdreamer) and outlives `docker compose down`.
WORKDIR /logdir
VOLUME ["/logdir"]
EXPOSE 7447 8080
ENTRYPOINT ["/usr/local/bin/selfdreamer-entrypoint"]
CMD ["selfdreamer-launch", "--help"]
USER 1000:1000
