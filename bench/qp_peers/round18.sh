#!/usr/bin/env bash
# Round 18 (issue 21, round 13): the member steps' helpers inlined, unsigned member-loop indices, and
# dual_sizes timing each solver after another and after itself. From the repository root, nothing
# else running; outputs in bench/qp_peers/round18/. About 12 min (plus 4 with OLD set).
# With OLD=<a checkout of 265f0b0> the small general sizes are also timed e2eqp alone (no peer
# between calls), the two checkouts alternated in three pairs of processes (ab_e2eqp.md).
set -euo pipefail
export PYTHONPATH=.
O=bench/qp_peers/round18
mkdir -p "$O"
S="2,4,0 3,6,1 4,8,0 6,12,2 8,16,0 5,20,0 5,40,0 10,60,2 20,100,0"
python bench/dual_sizes.py --sizes $S --batches 128 1024 --reps 9 --peers moreau proxsuite | grep "^|" > "$O/dual_sizes.md"
python bench/bound_sizes.py --cases di:3 di:5 di:8 di:10 di:20 proj:3 proj:5 proj:10 proj:20 six:5 p4:10 \
    --batches 128 1024 --reps 30 > "$O/bound_sizes.md"
python bench/qp.py --peers --families projection di_mpc chain_hard chain_soft random --batches 128 1024 \
    --solvers e2eqp moreau proxsuite --guard 20 --out "$O/families.md"
python bench/qp_thread_scaling.py > "$O/threads.md"
if [ -n "${OLD:-}" ]; then
    A="2,4,0 4,8,0 8,16,0 5,40,0 20,100,0"
    { echo "| checkout | n, m, p | B | e2eqp fwd+bwd ms (alone, back to back) |"; echo "|---|---|---|---|"
      for i in 1 2 3; do
        for v in HEAD OLD; do
          P=.; [ "$v" = OLD ] && P="$OLD"
          PYTHONPATH="$P" python bench/dual_sizes.py --sizes $A --batches 128 1024 --reps 15 --peers \
              | awk -F'|' -v v="$v" '/^\| [0-9]/ {printf "| %s |%s|%s|%s|\n", v, $2, $4, $5}'
        done
      done; } > "$O/ab_e2eqp.md"
fi
