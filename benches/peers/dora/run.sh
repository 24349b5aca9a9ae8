#!/usr/bin/env bash
# Runs the dora-rs peer loop (flow.yml) for FRAMES frames (default 900, 30 s) and prints its
# figures as cel-bench-loop prints ours. Needs: pip install dora-rs-cli==1.1.0 dora-rs==1.1.0
# pyarrow numpy (Python >= 3.11).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
frames="${1:-900}"
out="${RESULT:-$here/dora-loop.json}"
cd "$here"
FRAMES="$frames" RESULT="$out" dora run flow.yml --stop-after "$((frames / 30 + 30))s" >/dev/null
python3 "$here/report.py" "$out"
