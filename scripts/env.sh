# Source me: the run-time environment of the package (venv, ROS workspace overlay, headless GL).
_MEGAPOSE_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export AMENT_PREFIX_PATH="$_MEGAPOSE_ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
if [ -f "$_MEGAPOSE_ROOT/install/setup.bash" ]; then
  # colcon's setup scripts read unset variables: relax nounset while sourcing.
  case $- in *u*) set +u; source "$_MEGAPOSE_ROOT/install/setup.bash"; set -u;; *) source "$_MEGAPOSE_ROOT/install/setup.bash";; esac
fi
export PATH="$_MEGAPOSE_ROOT/.venv/bin:$PATH"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
unset _MEGAPOSE_ROOT
