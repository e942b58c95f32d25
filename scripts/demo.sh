#!/usr/bin/env bash
# Sets up (if needed) and runs the main job: the pose node in track mode on the bundled example
# (megapose-demo). Extra arguments go to megapose-demo (see --help).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
source "$ROOT/scripts/env.sh"
# Without arguments: the 72-rotation coarse grid, so the first frame takes seconds rather than minutes on a
# 2-core CPU (the 576 grid of the official models is --so3-grid-size 576).
if [ "$#" -eq 0 ]; then set -- --so3-grid-size 72; fi
exec megapose-demo "$@"
