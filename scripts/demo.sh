#!/usr/bin/env bash
# Sets up (if needed) and runs the main job: the pose node in track mode on the bundled example
# (megapose-demo). Extra arguments go to megapose-demo (see --help).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/setup.sh"
source "$ROOT/scripts/env.sh"
exec megapose-demo "$@"
