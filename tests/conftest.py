"""Shared fixtures: the nominal parameters and a helper to write parameter files."""

from __future__ import annotations

import pytest

from dsd_fmu.params import nominal as _nominal


@pytest.fixture(scope="session")
def nominal():
    """The shipped nominal parameter set."""
    return _nominal()


@pytest.fixture
def frictionless(nominal):
    """Nominal drive with every friction term zero (motor and link)."""
    return nominal.with_values(
        {
            "motor.b_M": 0.0,
            "link.regime1.b": 0.0,
            "link.regime1.M_FR": 0.0,
            "link.regime2.b": 0.0,
            "link.regime2.M_FR": 0.0,
        }
    )
