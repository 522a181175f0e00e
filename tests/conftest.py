"""Shared fixtures: the default design is computed once per test session."""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):   # see tools/__init__.py
    os.environ.setdefault(_var, "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def default_design():
    from gains.design import design
    return design()


@pytest.fixture(scope="session")
def default_table(default_design):
    from gains.table import GainTable
    return GainTable.from_design(default_design)


@pytest.fixture(scope="session")
def model():
    from gains.models.butterfly import Butterfly
    return Butterfly()
