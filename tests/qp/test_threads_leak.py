"""A 2-thread solve leaves torch's thread count alone (`qp/_threads.launch`).

numba's OpenMP layer sets the process's thread count on its first parallel launch, so the
check runs in a fresh interpreter, where that launch is the first one."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import torch
    from e2eqp_cli.qp import SolverOptions, solve_qp
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    M, n, m = 64, 12, 20
    A = torch.randn(n, n, generator=g, dtype=torch.float64)
    H = A @ A.T + n * torch.eye(n, dtype=torch.float64)
    G = torch.randn(m, n, generator=g, dtype=torch.float64)
    q = torch.randn(M, n, generator=g, dtype=torch.float64)
    h = torch.rand(M, m, generator=g, dtype=torch.float64)
    Gb = torch.cat([torch.eye(n), -torch.eye(n)]).double()
    hb = torch.full((M, 2 * n), 0.3, dtype=torch.float64)
    counts = []
    for G_, h_ in ((G, h), (Gb, hb)):       # the dual kernel, then the bound kernel
        for t in (2, 1, 2):
            z, info = solve_qp(H, q, G_, h_, options=SolverOptions(threads=t), return_info=True)
            assert bool((info.status == 0).all())
            counts.append(torch.get_num_threads())
        print(info.path)
    print(counts)
""")


def test_two_thread_solves_keep_torch_at_one_thread():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.split()
    assert "dual-kernel" in out.stdout and "bounds-kernel" in out.stdout, out.stdout
    assert lines[-1] == "1]" and out.stdout.strip().splitlines()[-1] == "[1, 1, 1, 1, 1, 1]", out.stdout
