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
# Parallel workers (pytest-xdist) share the folder their controller made (entries are
# written atomically, so two workers may build one at once): each function compiles once.
if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get("EHA_DESIGN_TEST_CACHE"):
    _CACHE = os.environ["EHA_DESIGN_TEST_CACHE"]
else:
    _CACHE = tempfile.mkdtemp(prefix="eha_design_test_cache_")
    os.environ["EHA_DESIGN_TEST_CACHE"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, True)
os.environ["EHA_DESIGN_CACHE_DIR"] = _CACHE
os.environ.pop("EHA_DESIGN_NO_CACHE", None)


@pytest.fixture
def small_plant_file() -> Path:
    return HERE / "data" / "small_eha.toml"
