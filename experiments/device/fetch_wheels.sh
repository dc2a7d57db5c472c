#!/usr/bin/env bash
# Run HERE (not on the device): downloads into .whl/ the wheels that the GPU machine lacks
# (Brax, MuJoCo, MJX and their missing needs, tyro for the CLI), for Python 3.12 on x86-64 Linux.
# Every device script sources setup.sh, which installs them there; pass carry [".whl"] to `run`.
# About 18 MB. mujoco-studio (8.7 MB: the native viewer and Filament renderer), pyopengl and glfw
# (3.3 MB: OpenGL rendering) stay out, although mujoco lists them: nothing here imports them
# (session 61, dev CPU: MJX walker2d steps with the three blocked), and the tracked tree plus
# these wheels must fit the 64 MiB that a device call carries.
# The versions are the ones the GPU results in docs/RESULTS.md ran with.
set -euo pipefail
cd "$(dirname "$0")/../.."
grep -qx "/.whl/" .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
platforms=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 \
         manylinux1_x86_64; do platforms+=(--platform "$p"); done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${platforms[@]}" -d .whl \
    brax==0.14.2 mujoco==4.0.1 mujoco-core==4.0.1 mujoco-mjx==3.17.0 \
    jaxopt==0.8.5 ml-collections==1.1.0 trimesh==5.2.5 tensorboardx==2.6.5 flask==3.1.3 \
    flask-cors==6.0.5 blinker==1.9.0 itsdangerous==2.2.0 \
    tyro==1.0.17 docstring-parser==0.18.0 typeguard==4.7.0
ls .whl | wc -l | xargs echo "wheels in .whl/:"
du -sh .whl
# (a tracked file deleted from the worktree is skipped, not an error after the downloads)
tracked=$(git ls-files -z | du -cb --files0-from=- 2>/dev/null | tail -1 | cut -f1 || true)
wheels=$(du -sb .whl | cut -f1)
echo "a device call carries $(( (tracked + wheels) / 1048576 )) MiB of its 64 MiB" \
     "(tracked files $(( tracked / 1048576 )) MiB, wheels $(( wheels / 1048576 )) MiB)"
