import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))  # for the independent reference modules next to the tests


@pytest.fixture
def small_plant_file() -> Path:
    return HERE / "data" / "small_eha.toml"
