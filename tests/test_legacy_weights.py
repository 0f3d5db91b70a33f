"""The legacy-format state-dict loader against torch's own (trusting) loader, and its refusals."""

import collections
import pickle

import pytest
import torch

from crt6d.model.legacy_weights import load_legacy_state_dict, load_state_dict


def _legacy_file(tmp_path, state):
    path = tmp_path / "w.pth"
    torch.save(state, path, _use_new_zipfile_serialization=False)
    return path


def test_legacy_round_trip_matches_torch_load(tmp_path):
    g = torch.Generator().manual_seed(0)
    base = torch.randn(6, 5, generator=g)
    state = collections.OrderedDict(
        w=torch.randn(4, 3, 3, 3, generator=g), b=torch.arange(7, dtype=torch.int64),
        h=torch.randn(5, generator=g).half(), view=base[1:4, 2:],  # a strided view into a shared storage
        t=base.t(), n=torch.tensor(3, dtype=torch.int64), mask=torch.tensor([True, False]))
    path = _legacy_file(tmp_path, state)
    ref = torch.load(path, weights_only=False)  # the trusting reference, on a file made here
    got = load_legacy_state_dict(path)
    assert list(got) == list(ref)
    for k in ref:
        assert got[k].dtype == ref[k].dtype and got[k].shape == ref[k].shape, k
        assert torch.equal(got[k], ref[k]), k
    assert torch.equal(load_state_dict(path)["w"], state["w"])


def test_zip_files_go_to_torch_safe_loader(tmp_path):
    path = tmp_path / "z.pth"
    torch.save({"a": torch.ones(2)}, path)
    assert torch.equal(load_state_dict(path)["a"], torch.ones(2))


class _Evil:
    def __reduce__(self):
        return (print, ("executed",))


def test_refuses_foreign_globals(tmp_path, capsys):
    path = _legacy_file(tmp_path, {"x": _Evil()})
    with pytest.raises(pickle.UnpicklingError, match=r"print: refused"):
        load_legacy_state_dict(path)
    assert "executed" not in capsys.readouterr().out


def test_refuses_non_legacy_file(tmp_path):
    path = tmp_path / "junk.pth"
    path.write_bytes(pickle.dumps(12345))
    with pytest.raises(ValueError, match="not a legacy torch file"):
        load_legacy_state_dict(path)
