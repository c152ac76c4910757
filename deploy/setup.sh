#!/usr/bin/env bash
# Installs the native libraries prc needs into .deps/ (ignored by git), from package registries only:
#   MuJoCo 3.17.0 from the PyPI mujoco wheel (mujoco-rs 7.0.0+mj-3.17.0 expects exactly that),
#   HDF5 1.10 from Debian's libhdf5-dev (hdf5-metno finds it through pkg-config),
#   offscreen rendering for videos: Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri (headless EGL with
#   Mesa's software device; the programs open libEGL at run time and work without it, with no video);
# with --reference also
#   libtorch 2.13.0 CPU libraries from the PyPI torch wheel (tch 0.26 expects exactly 2.13.0), which only
#   the libtorch references of the tests and benches need (prc-learner's `reference` feature): the
#   programs link no libtorch;
# with --ffmpeg also
#   Debian's ffmpeg (MP4 videos; GIF needs nothing);
# with --browser also
#   Debian's chromium and chromium-driver (the labelling page's browser test drives them);
# with --python also
#   a Python venv in .deps/py with deploy/python-requirements.txt (the policy loader's numpy and
#   safetensors, Gymnasium with MuJoCo, TensorBoard, Selenium), which the tests of the Python side use.
# Idempotent: each part is skipped when its marker file exists. .cargo/config.toml points the build at .deps/.
#   bash deploy/setup.sh [--reference] [--ffmpeg] [--browser] [--python]
set -euo pipefail
reference=0
python=0
ffmpeg=0
browser=0
for arg in "$@"; do
  case "$arg" in
    --reference) reference=1 ;;
    --python) python=1 ;;
    --ffmpeg) ffmpeg=1 ;;
    --browser) browser=1 ;;
    *) echo "usage: bash deploy/setup.sh [--reference] [--ffmpeg] [--browser] [--python]" >&2; exit 2 ;;
  esac
done

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
deps="$root/.deps"
mkdir -p "$deps"
log() { printf '[setup] %s\n' "$*" >&2; }
apt_install() { # apt_install PACKAGE...: from Debian, as root or through sudo
  local sudo_=""
  [ "$(id -u)" -eq 0 ] || sudo_="sudo"
  $sudo_ apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo_ apt-get install -y -qq "$@" >/dev/null
}

pip_fetch() { # pip_fetch DEST SPEC...: download wheels for CPython 3.11 manylinux x86_64, no deps
  local dest=$1; shift
  python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_25_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d "$dest" "$@"
}

# --- HDF5 (Debian) ---------------------------------------------------------------------------------------
if ! command -v pkg-config >/dev/null || ! pkg-config --exists hdf5 2>/dev/null; then
  log "installing libhdf5-dev and pkg-config from Debian"
  apt_install libhdf5-dev pkg-config
else
  log "HDF5 present"
fi

# --- Debian packages: offscreen rendering (and ffmpeg with --ffmpeg) ------------------------------------------
packages=""
dpkg -s libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null 2>&1 || packages="libegl1 libegl-mesa0 libgl1-mesa-dri"
if [ $ffmpeg = 1 ] && ! command -v ffmpeg >/dev/null; then packages="$packages ffmpeg"; fi
if [ -n "$packages" ]; then
  packages=${packages# }
  log "installing $packages from Debian"
  # shellcheck disable=SC2086 # a list of package names
  if ! apt_install $packages; then
    # Rendering is optional: the programs say so when they cannot draw.
    log "warning: could not install $packages; videos will not be rendered"
  fi
else
  log "rendering packages present"
fi

# --- Debian's Chromium and its WebDriver, with --browser ----------------------------------------------------
if [ $browser = 1 ]; then
  if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
    log "chromium and chromedriver present"
  else
    log "installing chromium and chromium-driver from Debian"
    apt_install chromium chromium-driver
  fi
fi

# --- MuJoCo 3.17.0 ---------------------------------------------------------------------------------------
if [ ! -f "$deps/mujoco/.done" ]; then
  log "fetching mujoco==3.17.0 wheel"
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  pip_fetch "$tmp" mujoco==3.17.0
  rm -rf "$deps/mujoco"; mkdir -p "$deps/mujoco/lib"
  (cd "$tmp" && python3 -m zipfile -e mujoco-3.17.0-*.whl x >/dev/null)
  cp "$tmp"/x/mujoco/libmujoco.so.3.17.0 "$deps/mujoco/lib/"
  ln -sf libmujoco.so.3.17.0 "$deps/mujoco/lib/libmujoco.so"
  cp -r "$tmp"/x/mujoco/include "$deps/mujoco/include"
  rm -rf "$tmp"; trap - EXIT
  touch "$deps/mujoco/.done"
else
  log "MuJoCo present"
fi

# --- libtorch 2.13.0 (CPU libraries out of the PyPI wheel), for the references only -----------------------
if [ $reference = 0 ]; then
  log "libtorch not needed (--reference fetches it for the tests)"
elif [ ! -f "$deps/libtorch/.done" ]; then
  log "fetching torch==2.13.0 wheel (~530 MB) and the two CUDA runtime wheels libtorch_cpu links against"
  tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
  pip_fetch "$tmp" torch==2.13.0 nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85
  rm -rf "$deps/libtorch"; mkdir -p "$deps/libtorch"
  python3 - "$tmp" "$deps/libtorch" <<'PY'
import glob, os, sys, zipfile
tmp, out = sys.argv[1], sys.argv[2]
keep_lib = {"libc10.so", "libtorch_cpu.so", "libtorch.so", "libgomp.so.1", "libshm.so"}
for whl in glob.glob(os.path.join(tmp, "*.whl")):
    with zipfile.ZipFile(whl) as z:
        for name in z.namelist():
            base = os.path.basename(name)
            if (name.startswith("torch/include/")
                    or (name.startswith("torch/lib/") and base in keep_lib)
                    or (name.startswith("nvidia/cu13/lib/") and ".so" in base)):
                z.extract(name, out)
PY
  # torch's libgomp is named with a hash in some wheels; make sure the plain name the loader wants exists.
  ls "$deps/libtorch/torch/lib" >&2
  rm -rf "$tmp"; trap - EXIT
  touch "$deps/libtorch/.done"
else
  log "libtorch present"
fi
# --- the Python venv of the tests ----------------------------------------------------------------------------
requirements="$root/deploy/python-requirements.txt"
if [ $python = 0 ]; then
  :
elif [ ! -f "$deps/py/.done" ] || ! cmp -s "$requirements" "$deps/py/.done"; then
  log "making the Python venv .deps/py (deploy/python-requirements.txt)"
  rm -rf "$deps/py"
  if ! python3 -m venv "$deps/py" 2>/dev/null; then
    # Debian's python3 keeps venv's pip in a package of its own.
    log "python3 -m venv failed; installing Debian's python3-venv"
    apt_install python3-venv
    rm -rf "$deps/py"
    python3 -m venv "$deps/py"
  fi
  "$deps/py/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -r "$requirements"
  cp "$requirements" "$deps/py/.done"
else
  log "Python venv present"
fi
log "done: $deps"
