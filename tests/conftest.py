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


def pytest_sessionstart(session):
    """The live fold's one-call kernel compiled (or loaded from numba's cache) once, before any test starts a
    service: on a fresh clone every service started would compile it beside its worker (~20 s of CPU each,
    ``frame_fold.prepare``) and fold with the chain of kernels meanwhile."""
    from eyesync.factors.kernels import frame_fold

    frame_fold.prepare()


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
