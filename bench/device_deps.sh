#!/usr/bin/env bash
# Fetch what the GPU machine lacks into .whl/ (wheels for Python 3.12, x86-64) and .gl/ (EGL/GL loader
# .debs), both git-ignored; carry both in the device call, then `bash bench/run_gpu.sh ...` installs them.
# Run once per checkout, from the repo root, on a machine where pip and apt can download.
set -euo pipefail
cd "$(dirname "$0")/.."
for d in /.whl/ /.gl/; do grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude; done
mkdir -p .whl .gl
plat=""
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  plat="$plat --platform $p"
done
# the device image has jax, flax, optax, orbax, chex, torch, transformers, h5py, opencv, matplotlib, rich, tqdm
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp $plat -d .whl \
  mujoco==3.3.0 metaworld==3.1.1 tyro==1.0.17 gymnasium==1.4.0 farama-notifications==0.0.6 docstring-parser==0.18.0 shtab==1.14.2 \
  typeguard==4.7.0 pyopengl==3.1.10 glfw==2.11.1 pytest==9.2.0 iniconfig==2.3.1 pluggy==1.7.0 \
  fastapi==0.168.1 starlette==1.10.0 pydantic==2.13.4 pydantic-core==2.46.4 uvicorn==0.58.0 httptools==0.9.0 \
  typing-inspection==0.4.2 annotated-types==0.7.0  # pytest: kernel tests on the GPU; fastapi..: bench/serve.py
o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
mkdir -p /tmp/amd64/partial
apt-get $o update > /dev/null
(cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
du -sh .whl .gl
