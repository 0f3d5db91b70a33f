import os
from pathlib import Path

import pytest

# Import torchvision (and with it torch._dynamo -> triton) before any test creates an EGL context:
# loading triton's CUDA libraries after Mesa's EGL is initialised segfaults in this process.
try:  # pragma: no cover - depends on the installed extras
    import torchvision  # noqa: F401
except ImportError:
    pass

REPO = Path(__file__).resolve().parents[1]
SHARED_LMO = Path(os.environ.get("CRT6D_LMO", REPO.parent / "shared" / "lmo"))


@pytest.fixture(scope="session")
def lmo_dir() -> Path:
    if not (SHARED_LMO / "models" / "models_info.json").exists():
        pytest.skip(f"LM-O data not found at {SHARED_LMO}")
    return SHARED_LMO
