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


@pytest.fixture(scope="module")
def example_messages() -> list[tuple[str, bytes]]:
    """The three-phase example log's input messages (topic, payload) in log order."""
    from eyesync.service.log import read_log

    path = EXAMPLES / "three_phases.mcap"
    if not path.exists():
        pytest.skip(f"{path} is absent (the example logs beside the repository)")
    return [(r.topic, r.data) for r in read_log(path) if r.topic != "estimate"]
