"""One module per paper experiment, each with `reproduce(ctx)` (see e2eqp_cli/reproduce.py)."""
