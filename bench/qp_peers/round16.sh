#!/bin/bash
# Round 16 (issue 21, round 11): the 2-thread speed-ups with the box reference beside them, the page faults per call, the sparse MPC after its
# reduction changed (with the double integrator in the same run), and the small bound-only sizes in alternating order. From the repository root,
# nothing else running. Outputs in bench/qp_peers/round16/ (the scripts' stdout). About 8 minutes.
set -e
export PYTHONPATH=.
O=bench/qp_peers/round16
mkdir -p $O
python bench/qp_thread_scaling.py > $O/threads.md
python bench/qp_thread_scaling.py > $O/threads_2.md
python bench/qp_thread_scaling.py > $O/threads_3_after_cache.md  # (taken after qp/_pool landed; the first two before)
python bench/page_faults.py > $O/page_faults.md
MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=1073741824 python bench/page_faults.py > $O/page_faults_malloc_env.md
python bench/qp.py --peers --families sparse_mpc di_mpc --batches 128 1024 --solvers e2eqp moreau proxsuite --guard 20 --out $O/families_sparse_di.md
python bench/bound_sizes.py --cases di:3 di:5 di:8 di:10 di:20 proj:3 proj:5 proj:10 proj:20 six:5 p4:10 --batches 128 1024 --reps 30 > $O/bound_sizes.md
