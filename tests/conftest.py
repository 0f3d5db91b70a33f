import importlib.util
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


@pytest.fixture
def script():
    """Import a file of scripts/ as a module: ``script("plot_train_log").main([...])``."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load
