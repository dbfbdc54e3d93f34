import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

from routes import no_route  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # On this shared 2-core machine, 2-thread torch ops slow down by orders of magnitude when
    # another process holds a core (the suite took > 300 s that way, 30 s at one thread).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def general_route_off(monkeypatch):
    """Make the general route raise: a call that succeeds went through a fused entry."""
    from e2eqp_cli.qp import layer

    monkeypatch.setattr(layer, "validate", no_route)
