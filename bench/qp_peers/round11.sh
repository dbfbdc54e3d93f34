#!/bin/bash
# Round 11 (issue 21, round 6): the final runs, from the repository root, nothing else running.
# Outputs in bench/qp_peers/round11/ (the .txt files are the scripts' stdout).
set -e
export PYTHONPATH=.
O=bench/qp_peers/round11
python bench/qp.py --peers --batches 128 1024 --training-step --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_nq.md
S="--solvers e2eqp moreau proxsuite --guard 20 --batches 128 1024"
python bench/qp.py --peers $S --seed 11 --families di_mpc chain_hard chain_soft --horizon 10 --out $O/h10.md
python bench/qp.py --peers $S --seed 11 --families random projection --n 30 --m 60 --p 0 --proj-n 20 --out $O/r30.md
python bench/qp.py --peers $S --seed 5 --families random --n 20 --m 100 --p 2 --out $O/r20.md
python bench/bound_sizes.py --cases di:5 di:10 di:20 six:10 proj:5 proj:10 --batches 128 1024 --reps 9 > $O/bound_sizes.txt
python bench/dual_sizes.py --sizes 10,20,2 20,40,4 40,80,0 60,150,10 40,100,0 100,60,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 3 > $O/dual_sizes.txt
python bench/qp_thread_scaling.py --rounds 4 > $O/threads.txt
python bench/qp_thread_scaling.py --rounds 2 --dtype float32 > $O/threads_f32.txt
python bench/qp_threads.py --batches 128 1024 --reps 7 > $O/f32_vs_f64.txt
# qpax in a process of its own, ended by --hang when its XLA program does not return
python bench/qp.py --peers --batches 128 --families projection di_mpc chain_hard random --solvers e2eqp moreau qpax qpax-f32 --guard 20 --hang 120 --out $O/qpax.md || echo "qpax run ended with exit $? (3: a call hung)"
python bench/cold_calls.py > $O/cold_calls.txt
