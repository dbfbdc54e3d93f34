"""LTI and double-integrator plants against their closed forms, and their validators."""

from __future__ import annotations

import pytest
import torch
from pydantic import ValidationError

from e2eqp_cli.plants import make_plant

A = [[1.0, 0.1], [0.0, 0.9]]
B = [[0.0], [0.1]]


def test_lti_step_and_output_closed_form():
    Bw = [[0.5, 0.0], [0.0, 0.2]]
    C = [[1.0, 1.0]]
    plant = make_plant("lti", {"A": A, "B": B, "Bw": Bw, "C": C, "dt": 0.1, "input_gain": 2.0})
    assert (plant.nx, plant.nu, plant.nw, plant.ny) == (2, 1, 2, 1)
    x = torch.tensor([[1.0, -2.0], [0.5, 0.3]], dtype=torch.float64)
    u = torch.tensor([[0.7], [-1.0]], dtype=torch.float64)
    w = torch.tensor([[0.1, 0.2], [0.0, -0.4]], dtype=torch.float64)
    At, Bt, Bwt, Ct = (torch.tensor(m, dtype=torch.float64) for m in (A, B, Bw, C))
    expected = x @ At.T + 2.0 * u @ Bt.T + w @ Bwt.T
    assert torch.allclose(plant.step(x, u, w), expected, atol=1e-15)
    assert torch.allclose(plant.output(x), x @ Ct.T, atol=1e-15)
    Al, Bl, Bwl = plant.linearize(x[0], u[0])
    assert torch.allclose(Al, At) and torch.allclose(Bl, 2.0 * Bt) and torch.allclose(Bwl, Bwt)


def test_lti_defaults_no_disturbance_identity_output():
    plant = make_plant("lti", {"A": A, "B": B, "dt": 0.5})
    assert plant.nw == 0 and plant.ny == 2 and plant.dt == 0.5
    x = torch.randn(3, 2, dtype=torch.float64)
    assert torch.equal(plant.output(x), x)
    assert plant.step(x, torch.zeros(3, 1), torch.zeros(3, 0)).shape == (3, 2)
    assert plant.linearize(x[0], torch.zeros(1))[2].shape == (2, 0)
    assert plant.state_names == ("x0", "x1") and plant.input_names == ("u0",)


@pytest.mark.parametrize(
    "override, message",
    [
        ({"A": []}, r"A must be a non-empty square matrix"),
        ({"A": [[1.0, 0.0]]}, r"A has 2 columns; expected 1 \(A must be square"),
        ({"A": [[1.0, 0.0], [1.0]]}, r"A is ragged"),
        ({"B": [[1.0]]}, r"B has 1 rows; expected 2 \(nx, the number of rows of A\)"),
        ({"B": [[], []]}, r"B has 0 columns; expected nu >= 1"),
        ({"Bw": [[1.0]]}, r"Bw has 1 rows; expected 2"),
        ({"Bw": [[1.0], [1.0, 2.0]]}, r"Bw is ragged"),
        ({"C": [[1.0, 0.0, 0.0]]}, r"C has 3 columns; expected 2 \(nx"),
        ({"C": []}, r"C has 0 rows"),
        ({"dt": 0.0}, r"dt\n.*greater than 0"),
        ({"input_gain": -1.0}, r"input_gain\n.*greater than 0"),
        ({"dt": float("nan")}, r"dt\n.*finite number"),
    ],
)
def test_lti_validation_messages(override, message):
    with pytest.raises(ValidationError, match=message):
        make_plant("lti", {"A": A, "B": B, "dt": 0.1, **override})


def test_double_integrator_matrices():
    dt, b, c = 0.1, 1.5, 0.4
    plant = make_plant("double_integrator", {"dt": dt, "input_gain": b, "damping": c})
    Al, Bl, Bwl = plant.linearize(torch.zeros(2), torch.zeros(1))
    assert torch.allclose(Al, torch.tensor([[1.0, dt], [0.0, 1.0 - c * dt]], dtype=torch.float64), atol=1e-15)
    assert torch.allclose(Bl, b * torch.tensor([[dt**2 / 2], [dt]], dtype=torch.float64), atol=1e-15)
    # Bw is the nominal input direction, independent of b and c (also under overrides)
    Bw_nom = torch.tensor([[dt**2 / 2], [dt]], dtype=torch.float64)
    assert torch.allclose(Bwl, Bw_nom, atol=1e-15)
    assert torch.allclose(plant.linearize(torch.zeros(2), torch.zeros(1), p={"input_gain": 3.0, "damping": 1.0})[2], Bw_nom)
    assert plant.operating_point("origin")[0].shape == (2,)
    assert plant.input_bounds() is None


def test_double_integrator_default_is_pure_double_integrator():
    plant = make_plant("double_integrator")
    assert (plant.dt, plant.params.input_gain, plant.params.damping) == (0.1, 1.0, 0.0)
    x = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(plant.step(x, torch.zeros(1, 1), torch.zeros(1, 1)), torch.tensor([[0.1, 1.0]], dtype=torch.float64))


@pytest.mark.parametrize(
    "override, field, message",
    [
        ({"dt": -0.1}, "dt", "greater than 0"),
        ({"damping": -0.01}, "damping", "greater than or equal to 0"),
        ({"input_gain": 0.0}, "input_gain", "greater than 0"),
    ],
)
def test_double_integrator_validation(override, field, message):
    with pytest.raises(ValidationError, match=rf"{field}\n.*{message}"):
        make_plant("double_integrator", override)
