import os
import sys

# As the CLI does (clients/cli.py): BLAS threads only slow eyesync's small matrices down.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
from pathlib import Path

import pytest

# Shared helpers (tests/jacobians.py) import as top-level modules.
sys.path.insert(0, str(Path(__file__).resolve().parent))

EXAMPLES = Path(__file__).resolve().parents[2] / "shared" / "examples"


@pytest.fixture
def examples_dir() -> Path:
    if not EXAMPLES.is_dir():
        pytest.skip(f"contract example logs not found at {EXAMPLES}")
    return EXAMPLES
