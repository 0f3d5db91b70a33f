"""crt6d.client is usable from the base install: it imports with torch blocked."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
sys.modules['torch'] = None          # any 'import torch' now raises ImportError
sys.modules['torchvision'] = None
import crt6d.client
import crt6d.client.types, crt6d.client.overlay, crt6d.client._grpc, crt6d.client._rest
import crt6d.client.predict, crt6d.client.stream, crt6d.client.cli
from crt6d.client import GrpcClient, AsyncGrpcClient, RestClient, AsyncRestClient, connect
c = connect('grpc://localhost:1'); c.close()
r = connect('http://localhost:1'); r.close()
assert sys.modules['torch'] is None
print('ok')
"""


def test_client_imports_without_torch():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_cli_help_without_torch():
    code = "import sys; sys.modules['torch']=None; from crt6d.client.cli import main; sys.exit(main(['predict','--help']))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "--server" in out.stdout
