#!/usr/bin/env bash
# The GPU path checked in one prepared, time-bounded run (issues 10 and 18): the learner cells
# (paper preset, float32 and bf16 autocast; mode off = eager for the 4 algorithms, then for selfdreamer
# off+graphs = eager in CUDA graphs, and in the budget left step+graphs and step = compiled whole, with
# and without CUDA graphs; every loss finite; ms/update, compile seconds, ops, GPU kernels, MFU, peak
# memory and hours per 1M env steps per cell, the fastest mode and precision recommended), the paper
# cloud (--device cuda) with 8 real edges for 3 minutes once they are up, and hours per 1M env steps.
#
#   bash benchmarks/gpu_check.sh                 # on a machine with CUDA: the full check, < 8 minutes
#   bash benchmarks/gpu_check.sh --smoke         # the CPU version (also the default without CUDA), ~1.5 min
#                                                #   (CUDA-graph cells SKIP there with the reason)
#   bash benchmarks/gpu_check.sh --prepare       # HERE, with network: .whl/ and .gl/ for a machine without
#   bash benchmarks/gpu_check.sh --help          # every option of benchmarks/gpu_check.py
#
# Installs nothing and needs no network. It uses $PYTHON, else the repo's .venv, else `python3`; if
# that Python cannot import this checkout as `selfdreamer`, it puts a link to the checkout on
# PYTHONPATH. Packages the stack needs that this Python lacks (dm_control, mujoco, zenoh, ...) are
# unpacked from the wheels in .whl/ (made by --prepare) into a temporary folder on PYTHONPATH, and
# the EGL loader libraries from .gl/*.deb (also --prepare) into a temporary folder on
# LD_LIBRARY_PATH, when the system has no libEGL. Writes its table to stdout and gpu_check.json,
# gpu_check.log, metrics.jsonl and the logs to $OUT if set, else to --out DIR if given.
# Exit status: 0 if every check passed or was skipped with a reason, 1 if any failed.
set -u -o pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
say() { echo "gpu-check: $*"; }

# the packages the cloud and the edges import that a bare CUDA image may lack (import names)
NEEDED="numpy yaml msgpack zstandard zenoh cryptography _cffi_backend dm_control dm_env mujoco OpenGL tensorboardX scipy lxml absl"
# the wheels --prepare fetches (versions of requirements.lock; cp312: the device image's Python 3.12)
WHEELS="mujoco==4.1.0 mujoco-core==4.1.0 dm_control==1.0.53 dm-env==2.0 PyOpenGL==4.0.0 eclipse-zenoh==1.10.2
        zstandard==0.26.0 tensorboardX==2.6.5 cryptography==51.0.1 cffi==2.1.1"
GL_DEBS="libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2"
WHL="${SD_WHEELS:-$REPO/.whl}" GL="${SD_GL_DEBS:-$REPO/.gl}"     # where --prepare puts them

prepare() {   # on a machine with network, for a device machine without it: carry .whl and .gl
  local py="${PYTHON:-python3}" pyver="${WHEEL_PYTHON:-3.12}"
  [ -x "$REPO/.venv/bin/python" ] && py="${PYTHON:-$REPO/.venv/bin/python}"
  mkdir -p "$WHL" "$GL"
  "$py" -m pip download -q --no-deps --only-binary=:all: --python-version "$pyver" --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$WHL" $WHEELS || return 1
  # dm_control's wheel is 56 MB, 38 of them locomotion assets the suite never loads: leave them out so
  # that what travels stays well under the device's 64 MiB
  "$py" - "$WHL" <<'EOF' || return 1
import glob, os, sys, zipfile
for path in glob.glob(os.path.join(sys.argv[1], "dm_control-*.whl")):
    drop = ("dm_control/locomotion/", "dm_control/blender/")
    with zipfile.ZipFile(path) as src:
        names = [n for n in src.namelist() if not n.startswith(drop)]
        if len(names) == len(src.namelist()):
            continue
        tmp = path + ".tmp"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for n in names:
                data = src.read(n)
                if n.endswith(".dist-info/RECORD"):
                    data = b"".join(l + b"\n" for l in data.splitlines() if not l.decode().startswith(drop))
                dst.writestr(src.getinfo(n), data)
    os.replace(tmp, path)
    print(f"gpu-check: {path} without locomotion/ and blender/ ({os.path.getsize(path) >> 20} MiB)")
EOF
  if command -v apt-get >/dev/null; then
    local o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
    mkdir -p /tmp/amd64/partial
    apt-get $o update -qq >/dev/null && (cd "$GL" && apt-get $o download -qq $GL_DEBS) || say "apt-get download failed: no $GL"
  fi
  say "prepared: $(du -sh "$WHL" | cut -f1) in $WHL, $(du -sh "$GL" | cut -f1) in $GL (.whl/ and .gl/ are git-ignored);" \
      "on the device: run(command='bash benchmarks/gpu_check.sh', carry=['.whl', '.gl'], timeout_s=540)"
}

case "${1:-}" in
  --prepare) prepare; exit $? ;;
  -h|--help) sed -n '2,22p' "$0"; echo; ;;
esac

# ---------------------------------------------------------------- which Python, which code
if [ -n "${PYTHON:-}" ]; then PY="$PYTHON"
elif [ -x "$REPO/.venv/bin/python" ]; then PY="$REPO/.venv/bin/python"
else PY="$(command -v python3 || command -v python)"; fi
if ! "$PY" -c 'import importlib.util as u, sys; sys.exit(u.find_spec("torch") is None)' 2>/dev/null; then
  say "FAIL setup: $PY has no torch (set PYTHON=/path/to/python with PyTorch)"; exit 1
fi
TMP_ROOT="$(mktemp -d "${TMPDIR:-/tmp}/sd-gpu-check-env.XXXXXX")"
trap 'rm -rf "$TMP_ROOT"' EXIT
here="$("$PY" -c 'import os, selfdreamer.benchmarks as b; print(os.path.dirname(os.path.dirname(os.path.realpath(b.__file__))))' 2>/dev/null)"
if [ "$here" != "$(realpath "$REPO")" ]; then     # not installed, or installed from another checkout
  mkdir -p "$TMP_ROOT/pkg" && ln -s "$REPO" "$TMP_ROOT/pkg/selfdreamer"
  export PYTHONPATH="$TMP_ROOT/pkg${PYTHONPATH:+:$PYTHONPATH}"
  say "code: $REPO as 'selfdreamer' through PYTHONPATH (the installed one: ${here:-none})"
fi

# ---------------------------------------------------------------- missing packages, from .whl/
missing() { "$PY" - $NEEDED <<'EOF'
import importlib.util, sys
print(" ".join(m for m in sys.argv[1:] if importlib.util.find_spec(m) is None))
EOF
}
MISSING="$(missing)"
if [ -n "$MISSING" ] && ls "$WHL"/*.whl >/dev/null 2>&1; then
  mkdir -p "$TMP_ROOT/site"
  "$PY" - "$WHL" "$TMP_ROOT/site" $MISSING <<'EOF'
import glob, os, shutil, sys, zipfile
wheels, site, missing = sys.argv[1], sys.argv[2], set(sys.argv[3:])
for path in sorted(glob.glob(os.path.join(wheels, "*.whl"))):
    with zipfile.ZipFile(path) as z:
        tops = {n.split("/")[0] for n in z.namelist()}
        mods = {t.split(".")[0] for t in tops if not t.endswith((".dist-info", ".data"))}
        if not mods & missing:
            continue                      # this Python has it: keep its own
        z.extractall(site)
    for data in glob.glob(os.path.join(site, "*.data")):       # purelib/platlib go to the top
        for kind in ("purelib", "platlib"):
            for item in glob.glob(os.path.join(data, kind, "*")):
                shutil.move(item, os.path.join(site, os.path.basename(item)))
        shutil.rmtree(data)
    print(f"gpu-check: unpacked {os.path.basename(path)} for {' '.join(sorted(mods & missing))}")
EOF
  export PYTHONPATH="$TMP_ROOT/site:$PYTHONPATH"
  MISSING="$(missing)"
fi
[ -n "$MISSING" ] && say "missing Python modules: $MISSING (the steps that need them FAIL; carry .whl/ from --prepare)"

# ---------------------------------------------------------------- EGL for the edges' rendering
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# (SD_GL_UNPACK=always unpacks them even where the system has libEGL: how a test checks this path)
if { [ "${SD_GL_UNPACK:-}" = always ] || ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; } && ls "$GL"/*.deb >/dev/null 2>&1; then
  mkdir -p "$TMP_ROOT/gl"
  for f in "$GL"/*.deb; do dpkg -x "$f" "$TMP_ROOT/gl"; done
  export LD_LIBRARY_PATH="$TMP_ROOT/gl/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  say "EGL: no libEGL.so.1 on the system; the loaders of $GL unpacked into $TMP_ROOT/gl"
fi
if [ -z "${__EGL_VENDOR_LIBRARY_FILENAMES:-}" ] && [ -f /usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json ] \
   && ! ls /usr/share/glvnd/egl_vendor.d/*nvidia* >/dev/null 2>&1; then
  export __EGL_VENDOR_LIBRARY_FILENAMES=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  say "EGL: NVIDIA's vendor file $__EGL_VENDOR_LIBRARY_FILENAMES"
fi

# ---------------------------------------------------------------- the check
export PYTHONUNBUFFERED=1
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total,memory.used \
  --format=csv,noheader 2>/dev/null | sed 's/^/gpu-check: nvidia-smi: /'
say "python $PY; $(nproc) CPUs; MUJOCO_GL=$MUJOCO_GL"
OUT_DIR="${OUT:-}"
for ((i = 1; i <= $#; i++)); do [ "${!i}" = "--out" ] && { j=$((i + 1)); OUT_DIR="${!j:-}"; }; done
if [ -n "$OUT_DIR" ]; then
  mkdir -p "$OUT_DIR"
  "$PY" -m selfdreamer.benchmarks.gpu_check --out "$OUT_DIR" "$@" 2>&1 | tee "$OUT_DIR/gpu_check.log"
else
  "$PY" -m selfdreamer.benchmarks.gpu_check "$@" 2>&1
fi
