"""`python -m e2eqp_cli ...` is the `e2eqp` command (the Makefile uses it: no activated venv needed)."""

from e2eqp_cli.cli import main

main()
