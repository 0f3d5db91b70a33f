"""A checkpoint's tensors are read into memory of their own: safetensors' ``load_file`` maps the file,
and pages that are never written stay backed by it, so a file overwritten in place (as ``cp
new.safetensors model.safetensors`` does) would change tensors that a server or a training run holds."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")


def _overwrite_in_place(path, value: bytes = b"\x7f") -> None:
    import json
    import struct

    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    with open(path, "r+b") as f:  # same inode, same layout, other bytes in every tensor
        for name, info in header.items():
            if name != "__metadata__":
                lo, hi = info["data_offsets"]
                f.seek(8 + n + lo)
                f.write(value * (hi - lo))


def test_read_tensors_is_not_changed_by_an_in_place_overwrite(tmp_path):
    from safetensors.torch import save_file

    from crt6d.model.checkpoint import read_tensors

    path = tmp_path / "a.safetensors"
    want = {"objects.keypoints": torch.arange(3000, dtype=torch.float32).reshape(10, 100, 3),
            "model.w": torch.linspace(-1, 1, 4096)}
    save_file(want, str(path))
    got = read_tensors(path)
    _overwrite_in_place(path)
    assert all(torch.equal(got[k], v) for k, v in want.items())
    assert not torch.equal(read_tensors(path)["model.w"], want["model.w"])  # the file did change


def test_a_loaded_model_survives_an_in_place_overwrite(tmp_path):
    import numpy as np

    from crt6d.model.checkpoint import load_checkpoint, make_random_checkpoint, save_checkpoint

    torch.manual_seed(0)
    first = load_checkpoint(make_random_checkpoint(tmp_path / "random.safetensors", preset="tiny"))
    path = save_checkpoint(tmp_path / "a.safetensors", first.model, first.config, first.objects)
    loaded = load_checkpoint(path)
    before = {k: v.clone() for k, v in loaded.model.state_dict().items()}
    kp = loaded.objects.keypoints.copy()
    _overwrite_in_place(path)
    after = loaded.model.state_dict()
    assert [k for k in before if not torch.equal(before[k], after[k])] == []
    assert np.array_equal(loaded.objects.keypoints, kp)
