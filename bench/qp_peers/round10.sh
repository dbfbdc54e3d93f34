#!/bin/bash
# Round 10 (issue 21, round 5): the integrator's final runs, from the repository root, nothing
# else running. Outputs in bench/qp_peers/round10/ (the .txt files are the scripts' stdout).
set -e
export PYTHONPATH=.
O=bench/qp_peers/round10
python bench/qp.py --peers --batches 128 1024 --training-step --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_nq.md
S="--solvers e2eqp moreau proxsuite --guard 20 --batches 128 1024"
python bench/qp.py --peers $S --seed 11 --families di_mpc chain_hard chain_soft --horizon 10 --out $O/h10.md
python bench/qp.py --peers $S --seed 11 --families random projection --n 30 --m 60 --p 0 --proj-n 20 --out $O/r30.md
python bench/qp.py --peers $S --seed 5 --families random --n 20 --m 100 --p 2 --out $O/r20.md
python bench/bound_sizes.py --cases di:5 di:10 di:20 six:10 proj:5 proj:10 --batches 128 1024 --reps 9 > $O/bound_sizes.txt
python bench/dual_sizes.py --sizes 10,20,2 20,40,4 40,80,0 60,150,10 40,100,0 100,60,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 3 > $O/dual_sizes.txt
python bench/qp_thread_scaling.py --rounds 4 > $O/threads.txt
python bench/qp.py --peers --batches 1024 --solvers e2eqp e2eqp-2t --out $O/twothreads.md
# qpax in a process of its own (it hung in the all-peers run: families_qpax_hung.md is what that run wrote)
timeout 300 python bench/qp.py --peers --batches 128 --families random --solvers e2eqp moreau qpax qpax-f32 proxsuite --guard 20 --out $O/random_qpax.md
