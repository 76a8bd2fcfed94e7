#!/usr/bin/env bash
# Long run of the contention guarantees (Lemmas 4.3.2-4.3.4, Theorem 4.3.1) over random swarms:
#   bash benchmarks/soak_guarantees.sh [EXAMPLES]     (default 2000, about 12 minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
GUARANTEE_EXAMPLES=${1:-2000} .venv/bin/python -m pytest -q tests/unit/test_guarantees.py -k random_swarms -p no:cacheprovider
