import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_LMO = Path(os.environ.get("CRT6D_LMO", REPO.parent / "shared" / "lmo"))


@pytest.fixture(scope="session")
def lmo_dir() -> Path:
    if not (SHARED_LMO / "models" / "models_info.json").exists():
        pytest.skip(f"LM-O data not found at {SHARED_LMO}")
    return SHARED_LMO
