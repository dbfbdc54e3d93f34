#!/bin/bash
# Round 14 (issue 21, round 9): the fast entries' calls cut to what a cold cache pays for (no torch op on a memo hit, compiled calls that allocate and
# count, Function's C apply), forward_member within 30 parameters and a member's whole step inlined into its loop. From the repository root,
# nothing else running. Outputs in bench/qp_peers/round14/ (the scripts' stdout).
set -e
export PYTHONPATH=.
O=bench/qp_peers/round14
mkdir -p $O
python bench/qp.py --peers --batches 128 1024 --training-step --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_nq.md
python bench/bound_sizes.py --cases di:5 di:10 di:20 proj:5 proj:10 --batches 128 1024 --reps 15 > $O/bound_sizes.txt
python bench/bound_sizes.py --cases di:3 di:8 six:5 p4:10 proj:3 proj:20 --batches 128 1024 --reps 15 > $O/bound_sizes_unseen.txt
python bench/dual_sizes.py --sizes 10,20,2 20,40,4 40,80,0 60,150,10 40,100,0 100,60,0 --batches 128 1024 --reps 5 --peers moreau proxsuite --seed 3 > $O/dual_sizes.txt
python bench/dual_sizes.py --sizes 10,20,2 12,30,3 8,16,0 --batches 128 1024 --reps 9 --peers moreau proxsuite --seed 0 > $O/dual_sizes_small.txt
python bench/qp_thread_scaling.py --mode blocked --rounds 3 > $O/threads.txt
python bench/cold_calls.py --cases di:5 proj:5 dual:10,20,2 dual:20,40,4 > $O/cold_calls.txt
