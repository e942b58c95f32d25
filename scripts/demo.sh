#!/usr/bin/env bash
# Sets up (if needed) and runs the main job on bundled data. Until the pipeline and the embedded
# default model land, the main job is the renderer benchmark (RGB + normals + depth, 240x320).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
source "$ROOT/scripts/env.sh"
exec megapose-bench render "$@"
