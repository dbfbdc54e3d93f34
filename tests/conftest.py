"""Test-wide edges: float64 and one intra-op thread (see cli._edge_defaults)."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _torch_edges():
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    yield
