import pytest

from companion.guidance.scenario import Scenario


@pytest.fixture
def case1():
    """Paper Case 1 common parameters (paper-cases.md)."""
    return Scenario(engagement_time=60.0)
