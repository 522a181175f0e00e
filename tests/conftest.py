"""Shared fixtures: the default design is computed once per test session."""
from __future__ import annotations

import pytest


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
