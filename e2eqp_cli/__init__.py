"""e2eqp: experiment runner for end-to-end QP-based policies."""

__version__ = "0.1.0"
