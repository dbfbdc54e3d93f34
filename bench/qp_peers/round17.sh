#!/usr/bin/env bash
# Round 17 (issue 21, round 12): over-determined vertices on the compiled dual path. About 3 min.
# Run from the repository root on a quiet machine; outputs in bench/qp_peers/round17/.
# The "_before" files were made the same way from a checkout of 7cb0279 (PYTHONPATH pointing at it).
set -euo pipefail
out=bench/qp_peers/round17
mkdir -p "$out"
PYTHONPATH=. python bench/degenerate.py > "$out/degenerate.md"
PYTHONPATH=. python bench/dual_sizes.py --sizes 2,4,0 3,6,1 4,8,0 6,12,2 8,16,0 5,20,0 5,40,0 10,60,2 20,100,0 \
    --batches 128 1024 --reps 9 --peers moreau proxsuite | grep "^|" > "$out/dual_sizes.md"
