import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SCENARIOS = os.path.join(ROOT, "scenarios")


@pytest.fixture(scope="session")
def scenario_path():
    return lambda name: os.path.join(SCENARIOS, f"{name}.toml")
