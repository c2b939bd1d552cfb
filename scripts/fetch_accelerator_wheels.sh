#!/usr/bin/env bash
# Download, into an ignored .whl/, the wheels that the accelerator machine (Python 3.12, x86-64,
# CUDA JAX, flax, optax, orbax, numba, scipy, pillow, tqdm, tensorboard already there; no
# network there) lacks for generation and training: MuJoCo (with the GLFW and PyOpenGL modules it
# imports), trimesh and the three libraries the procedural objects use, ml_collections and
# tensorboardX. Versions are this project's venv's, each wheel fetched once (--no-deps).
# open3d is too big to carry: generation and training never import it. Also downloads, into an
# ignored .gl/, the amd64 Debian packages of the EGL and GL loaders that MuJoCo's off-screen
# rendering needs there (accelerator_run.sh unpacks them when .gl/ travels; apt-get must work here).
#
#   bash scripts/fetch_accelerator_wheels.sh        # then carry .whl and .gl, run accelerator_run.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out=.whl
max_mb=40
python=${PYTHON:-python3}
[ -x .venv/bin/python ] && python=.venv/bin/python

if [ -d .git ] && ! grep -qx '/.whl/' .git/info/exclude 2>/dev/null; then
  echo '/.whl/' >> .git/info/exclude
fi
packages=(
  mujoco==4.1.0 mujoco-core==4.1.0 glfw==2.11.1 PyOpenGL==4.0.0
  trimesh==5.2.5 manifold3d==4.0.0 shapely==2.2.0 rtree==1.4.1
  ml-collections==1.1.0 tensorboardX==2.6.5
)
platforms=()
for p in manylinux_2_17 manylinux2014 manylinux1 manylinux_2_24 manylinux_2_27 manylinux_2_28 \
  manylinux_2_31 manylinux_2_34 manylinux_2_35; do
  platforms+=(--platform "${p}_x86_64")
done
mkdir -p "$out"
"$python" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --implementation cp "${platforms[@]}" --platform any -d "$out" "${packages[@]}"
mb=$(du -sm "$out" | cut -f1)
echo "fetch_accelerator_wheels: $(ls "$out"/*.whl | wc -l) wheels, ${mb} MB in $out"
if [ "$mb" -gt "$max_mb" ]; then
  echo "fetch_accelerator_wheels: $out holds ${mb} MB, more than ${max_mb} MB: remove old wheels" >&2
  exit 1
fi

# The EGL/GL loaders for MuJoCo's rendering there (the driver itself is on that machine).
gl=.gl
if [ -d .git ] && ! grep -qx '/.gl/' .git/info/exclude 2>/dev/null; then
  echo '/.gl/' >> .git/info/exclude
fi
mkdir -p "$gl" /tmp/amd64/partial
apt_opts=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
apt-get "${apt_opts[@]}" update -qq
(cd "$gl" && apt-get "${apt_opts[@]}" download -qq libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 \
  libglx0 libgles2)
echo "fetch_accelerator_wheels: $(ls "$gl"/*.deb | wc -l) GL packages in $gl"
