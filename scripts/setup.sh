#!/usr/bin/env bash
# One idempotent set-up for a fresh machine: creates .venv/ in the checkout (Python 3.11), installs the
# pinned dependencies, checks the headless GL driver, and builds the ROS workspace (install/).
# Re-running it is cheap: each step is skipped when its inputs have not changed.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
cd "$ROOT"
say() { printf '[setup] %s\n' "$*" >&2; }

# 1. Python 3.11 virtual environment.
PY311="${MEGAPOSE_PYTHON:-$(command -v python3.11 || true)}"
if [ -z "$PY311" ]; then
  say "ERROR: python3.11 not found (the ROS 2 Jazzy wheels are cp311 only). Install Python 3.11 or set MEGAPOSE_PYTHON."
  exit 1
fi
if [ ! -x "$VENV/bin/python" ]; then
  say "creating $VENV with $PY311"
  "$PY311" -m venv "$VENV"
fi
PY="$VENV/bin/python"

# 2. Pinned dependencies (re-installed only when a requirements file changes).
stamp="$VENV/.megapose_requirements.sha256"
want="$(cat requirements/*.txt scripts/setup.sh setup.py | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]; then
  say "installing pinned Python dependencies (a few minutes on a fresh machine)"
  "$PY" -m pip install -q --disable-pip-version-check -r requirements/core.txt -r requirements/ros.txt -r requirements/train.txt -r requirements/test.txt
  # pyrender's metadata pins PyOpenGL==3.1.0, which cannot create a headless context: install it alone.
  "$PY" -m pip install -q --disable-pip-version-check --no-deps "pyrender==0.1.45"
  # The ROS message wheels export CMake include paths of their build machine; point them at this venv.
  PYINC="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
  NPINC="$("$PY" -c 'import numpy; print(numpy.get_include())')"
  sed -i -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$NPINC#g" \
         -e "s#/opt/python/cp311-cp311/include/python3.11#$PYINC#g" \
         "$VENV"/share/*/cmake/export_*__rosidl_generator_pyExport.cmake
  "$PY" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$ROOT"
  echo "$want" > "$stamp"
fi

# 3. Headless OpenGL: Mesa EGL (llvmpipe) is preferred; OSMesa is the fallback.
if ! ldconfig -p | grep -q 'libEGL_mesa\|libOSMesa'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "no Mesa EGL/OSMesa driver found: installing libegl-mesa0 libgl1-mesa-dri libosmesa6"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q libegl-mesa0 libgl1-mesa-dri libosmesa6 >/dev/null
  else
    say "WARNING: no headless GL driver (Mesa EGL or OSMesa) found. Install e.g. 'apt-get install libegl-mesa0 libgl1-mesa-dri' (or libosmesa6); rendering will fail until then."
  fi
fi

# 4. ROS workspace: colcon builds the package (ament_python) and any interface packages under ros_interfaces/.
# A real interface package (e.g. vision_msgs or tf2_msgs of a ROS install on this machine) wins over the
# copy carried in ros_interfaces/.
ws_stripped() { printf '%s' "${1:-}" | tr ':' '\n' | grep -v "^$ROOT/install/" | paste -sd: -; }
has_real() {  # $1 = package, $2 = one of its messages
  PYTHONPATH="$(ws_stripped "${PYTHONPATH:-}")" LD_LIBRARY_PATH="$(ws_stripped "${LD_LIBRARY_PATH:-}")" "$PY" -c \
    "from $1.msg import $2 as M; M.__class__.__import_type_support__()" >/dev/null 2>&1
}
declare -A probe_msg=([vision_msgs]=Detection2DArray [tf2_msgs]=TFMessage [moveit_msgs]=CollisionObject
                      [object_recognition_msgs]=ObjectType)
real_interfaces=""
colcon_paths=(.)
for d in ros_interfaces/*/; do
  if [ ! -f "$d/package.xml" ]; then continue; fi
  name="$(basename "$d")"
  if [ -n "${probe_msg[$name]:-}" ] && has_real "$name" "${probe_msg[$name]}"; then
    say "$name is already available outside this workspace: not building ros_interfaces/$name"
    rm -rf "$ROOT/install/$name" "$ROOT/build/$name"; real_interfaces+=" $name"; continue
  fi
  colcon_paths+=("${d%/}")
done
bstamp="$ROOT/install/.megapose_build.sha256"
bwant="$( (echo "$want" "real_interfaces=$real_interfaces"; cat package.xml setup.py setup.cfg
           if [ -d ros_interfaces ]; then find ros_interfaces -type f | sort | xargs -r cat; fi
           # install/ holds a copy of the Python packages: rebuild it when their sources change.
           find megapose_core megapose_ros msg_adapters config launch -type f \( -name '*.py' -o -name '*.npz' -o -name '*.frag' \
             -o -name '*.vert' -o -name '*.json' -o -name '*.yaml' \) | sort | xargs -r sha256sum) | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$bstamp" 2>/dev/null || true)" != "$bwant" ] || [ ! -d install ]; then
  say "colcon build (${colcon_paths[*]})"
  ( export AMENT_PREFIX_PATH="$VENV"; source "$VENV/bin/activate";
    colcon --log-base "$ROOT/log" build --base-paths "${colcon_paths[@]}" --build-base "$ROOT/build" \
      --install-base "$ROOT/install" --event-handlers console_cohesion- summary- >"$ROOT/log_colcon.txt" 2>&1 ) \
    || { say "ERROR: colcon build failed, see $ROOT/log_colcon.txt"; tail -30 "$ROOT/log_colcon.txt" >&2; exit 1; }
  echo "$bwant" > "$bstamp"
fi
say "ready: $VENV"
