#!/bin/bash
# Round 13 (issue 21, round 8): every call frees its own graph in its own time (qp_peers._call), and the dual of m <= n - p rows is a bound QP (_dual_bound), from the
# repository root, nothing else running. Outputs in bench/qp_peers/round13/ (the scripts' stdout).
set -e
export PYTHONPATH=.
O=bench/qp_peers/round13
mkdir -p $O
python bench/qp.py --peers --batches 128 1024 --training-step --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_nq.md
S="--solvers e2eqp moreau proxsuite --guard 20 --batches 128 1024"
python bench/qp.py --peers $S --seed 11 --families chain_hard chain_soft --horizon 10 --out $O/h10.md
python bench/qp.py --peers $S --seed 11 --families random --n 30 --m 60 --p 0 --out $O/r30.md
python bench/qp.py --peers $S --seed 5 --families random --n 20 --m 100 --p 2 --out $O/r20.md
python bench/dual_sizes.py --sizes 10,20,2 20,40,4 40,80,0 60,150,10 40,100,0 100,60,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 3 > $O/dual_sizes.txt
python bench/dual_sizes.py --sizes 80,40,5 200,100,0 30,25,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 7 > $O/dual_sizes_unseen.txt
python bench/bound_sizes.py --cases di:5 di:10 di:20 proj:5 proj:10 --batches 128 1024 > $O/bound_sizes.txt
python bench/qp_thread_scaling.py --rounds 2 > $O/threads.txt
python bench/cold_calls.py --cases di:5 proj:5 dual:10,20,2 dual:20,40,4 > $O/cold_calls.txt
