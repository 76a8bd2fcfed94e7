#!/usr/bin/env bash
# The paper's three cases with real processes (uav-sitl, the radio medium, ten uav-agent
# processes): 600 s of scenario time each, about 11 minutes each of wall time.
#   bash benchmarks/real_paper_cases.sh [OUT_DIR]
# Prints each run's outcome; the figures are in docs/launcher.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/real-paper}
for n in 1 2 3; do
  .venv/bin/uav-launch "configs/paper-case$n.toml" --out "$out/case$n" || true
  .venv/bin/python - "$out/case$n/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
[loss] = s["losses"]
print(s["scenario"], "min_separation_m", s["min_separation_m"], "replacement", loss["replacement"], "recovery", loss["recovery"], "violations", s["violations"])
PY
done
