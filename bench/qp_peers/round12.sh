#!/bin/bash
# Round 12 (issue 21, round 7): the general-constraint runs after the fused dual entry, from the
# repository root, nothing else running. Outputs in bench/qp_peers/round12/ (the scripts' stdout).
set -e
export PYTHONPATH=.
O=bench/qp_peers/round12
mkdir -p $O
python bench/qp.py --peers --batches 128 1024 --training-step --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_nq.md
S="--solvers e2eqp moreau proxsuite --guard 20 --batches 128 1024"
python bench/qp.py --peers $S --seed 11 --families chain_hard chain_soft --horizon 10 --out $O/h10.md
python bench/qp.py --peers $S --seed 11 --families random --n 30 --m 60 --p 0 --out $O/r30.md
python bench/qp.py --peers $S --seed 5 --families random --n 20 --m 100 --p 2 --out $O/r20.md
python bench/dual_sizes.py --sizes 10,20,2 20,40,4 40,80,0 60,150,10 40,100,0 100,60,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 3 > $O/dual_sizes.txt
python bench/qp_thread_scaling.py --rounds 2 > $O/threads.txt
python bench/cold_calls.py --cases dual:10,20,2 dual:20,40,4 > $O/cold_calls.txt
