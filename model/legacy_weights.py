"""Load a state dict saved in torch's legacy (pre-1.6, non-zip) format without running its pickle.

torch >= 2.16 refuses ``torch.load(..., weights_only=True)`` on that format, and ``weights_only=False``
would execute whatever the pickle names. The EfficientNet-Lite0 ImageNet weights on PyPI are in it. The
format: three small pickles (magic number, protocol version, system info), the object pickle whose
tensors refer to storages by persistent id, a pickle of the storage keys, then per key an int64
element count and the raw little-endian data. Only plain containers, ``_rebuild_tensor_v2`` and the
typed storage classes are accepted; any other global is refused."""

from __future__ import annotations

import collections
import pickle
from pathlib import Path

import torch

_MAGIC = 0x1950A86A20F9469CFC6C
_DTYPES = {"FloatStorage": torch.float32, "DoubleStorage": torch.float64, "HalfStorage": torch.float16,
           "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
           "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8,
           "BoolStorage": torch.bool}


class _Pending:
    def __init__(self, key: str, offset: int, size, stride) -> None:
        self.key, self.offset, self.size, self.stride = key, offset, tuple(size), tuple(stride)


def _rebuild(storage, offset, size, stride, requires_grad=False, hooks=None, *rest):
    return _Pending(storage, offset, size, stride)


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, storages: dict) -> None:
        super().__init__(f)
        self.storages = storages

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild
        if module == "torch" and name in _DTYPES:
            return _DTYPES[name]
        raise pickle.UnpicklingError(f"legacy weights file names {module}.{name}: refused")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
        dtype, key = pid[1], str(pid[2])
        if not isinstance(dtype, torch.dtype):
            raise pickle.UnpicklingError(f"unexpected storage type {dtype!r}")
        self.storages.setdefault(key, dtype)
        return key


def load_legacy_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """``{name: tensor}`` of a legacy-format state dict file (CPU tensors)."""
    with open(path, "rb") as f:
        if pickle.load(f) != _MAGIC:
            raise ValueError(f"{path}: not a legacy torch file")
        if pickle.load(f) != 1001:
            raise ValueError(f"{path}: unsupported legacy protocol")
        sys_info = pickle.load(f)
        if not isinstance(sys_info, dict) or not sys_info.get("little_endian", True):
            raise ValueError(f"{path}: big-endian or unreadable system info")
        dtypes: dict[str, torch.dtype] = {}
        obj = _Unpickler(f, dtypes).load()
        keys = pickle.load(f)
        data: dict[str, torch.Tensor] = {}
        for key in keys:
            dtype = dtypes[str(key)]
            numel = int.from_bytes(f.read(8), "little")
            nbytes = numel * torch.empty((), dtype=dtype).element_size()
            raw = f.read(nbytes)
            if len(raw) != nbytes:
                raise ValueError(f"{path}: truncated storage {key}")
            data[str(key)] = torch.frombuffer(bytearray(raw), dtype=dtype) if numel else torch.empty(0, dtype=dtype)
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a state dict")
    out = {}
    for name, v in obj.items():
        if not isinstance(v, _Pending):
            raise ValueError(f"{path}: entry {name!r} is not a tensor")
        out[name] = torch.as_strided(data[v.key], v.size, v.stride, v.offset).clone()
    return out


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from a zip-format file (torch's safe loader) or a legacy one (the loader above)."""
    with open(path, "rb") as f:
        is_zip = f.read(4) == b"PK\x03\x04"
    if is_zip:
        return torch.load(path, map_location="cpu", weights_only=True)
    return load_legacy_state_dict(path)
