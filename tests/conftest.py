import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))  # for the independent reference modules next to the tests

# The tests never read or write the user's cache (eha_design.numeric.cache): one private
# cache folder for the session, outside the working directory and outside the TMPDIR the
# subprocess tests give their runs (set before any test imports the package).
_CACHE = tempfile.mkdtemp(prefix="eha_design_test_cache_")
os.environ["EHA_DESIGN_CACHE_DIR"] = _CACHE
os.environ.pop("EHA_DESIGN_NO_CACHE", None)
atexit.register(shutil.rmtree, _CACHE, True)


@pytest.fixture
def small_plant_file() -> Path:
    return HERE / "data" / "small_eha.toml"
