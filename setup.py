"""Packaging beyond what pyproject.toml can say: the shipped specs (top-level `specs/`, where the
README and the tests name them) are installed as package data of `e2eqp_cli.specs`, so that
`e2eqp reproduce` works from an installed package, not only from a checkout."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["e2eqp_cli*"]) + ["e2eqp_cli.specs"],
    package_dir={"e2eqp_cli.specs": "specs"},
    package_data={"e2eqp_cli.specs": ["*.yaml", "*.py", "*.npz", "*.csv", "models/*.xml"],
                  "e2eqp_cli.logs": ["layouts/*.json"]},  # the Foxglove layouts shipped per experiment
)
