#!/usr/bin/env bash
# Long run of the contention guarantees (Lemmas 4.3.2-4.3.4, Theorem 4.3.1) over random swarms,
# under the "thorough" hypothesis profile (tests/conftest.py: 2000 swarms, about 12 minutes):
#   bash benchmarks/soak_guarantees.sh
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/python -m pytest -q tests/unit/test_guarantees.py -k random_swarms -p no:cacheprovider -n 0 --hypothesis-profile thorough
