"""BOP results files (``docs/bop_challenge_2019.md`` of the BOP toolkit): writer, reader, name check.

One CSV with the header ``scene_id,im_id,obj_id,score,R,t,time`` and one row per estimate:
``R`` = 9 row-major values of the model->camera rotation separated by spaces, ``t`` = 3 values in mm
separated by spaces, ``time`` = seconds spent on the whole IMAGE (the same value on every row of that
image; -1 when unknown). The file name is ``METHOD_DATASET-SPLIT.csv`` (optionally
``METHOD_DATASET-SPLIT-SPLITTYPE.csv``) where METHOD and DATASET contain neither ``_`` nor ``-``.
"""

from __future__ import annotations

import os
import re
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bop_ar import Estimate

__all__ = ["HEADER", "ResultName", "parse_result_filename", "result_filename", "write_results", "read_results"]

HEADER = "scene_id,im_id,obj_id,score,R,t,time"
_PART = r"[^_\-/\\\s]+"
_NAME_RE = re.compile(rf"^(?P<method>{_PART})_(?P<dataset>{_PART})-(?P<split>[^_\-/\\\s]+)(?:-(?P<split_type>[^_/\\\s]+))?\.csv$")


@dataclass(frozen=True)
class ResultName:
    method: str
    dataset: str
    split: str
    split_type: str | None = None


def parse_result_filename(path: str | os.PathLike) -> ResultName:
    """Split ``METHOD_DATASET-SPLIT[-SPLITTYPE].csv`` (the base name of ``path``) into its parts;
    raises ValueError naming the rule that is broken."""
    name = os.path.basename(os.fspath(path))
    m = _NAME_RE.match(name)
    if m is None:
        raise ValueError(
            f"BOP results file name {name!r} must be METHOD_DATASET-SPLIT.csv with no '_' or '-' inside "
            "METHOD or DATASET (e.g. crt6d_lmo-test.csv)")
    return ResultName(m["method"], m["dataset"], m["split"], m["split_type"])


def result_filename(method: str, dataset: str, split: str, split_type: str | None = None) -> str:
    """Build (and validate) ``METHOD_DATASET-SPLIT[-SPLITTYPE].csv``."""
    name = f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "") + ".csv"
    parse_result_filename(name)
    return name


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{float(v):.8g}" for v in np.asarray(values, dtype=np.float64).reshape(-1))


def write_results(path: str | os.PathLike, estimates: Iterable[Estimate], validate_name: bool = True) -> Path:
    """Write a BOP'19 results CSV. With ``validate_name`` the file name must follow the BOP rule.
    Raises ValueError if the rows of one image carry different times (the format forbids it)."""
    path = Path(path)
    if validate_name:
        parse_result_filename(path)
    rows = list(estimates)
    times: dict[tuple[int, int], float] = {}
    for e in rows:
        k = (int(e.scene_id), int(e.im_id))
        if k in times and abs(times[k] - float(e.time)) > 1e-6:
            raise ValueError(f"scene {k[0]} image {k[1]}: rows have different times ({times[k]} vs {e.time})")
        times.setdefault(k, float(e.time))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(HEADER + "\n")
        for e in rows:
            f.write(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{float(e.score):.8g},"
                    f"{_fmt(e.R)},{_fmt(e.t)},{float(e.time):.6f}\n")
    return path


def read_results(path: str | os.PathLike, validate_name: bool = False) -> list[Estimate]:
    """Read a BOP'19 results CSV (header required, ``time`` column optional -> -1)."""
    path = Path(path)
    if validate_name:
        parse_result_filename(path)
    out = []
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().replace(" ", "")
        cols = header.split(",")
        need = ["scene_id", "im_id", "obj_id", "score", "R", "t"]
        if cols[: len(need)] != need:
            raise ValueError(f"{path}: header must start with {','.join(need)}, got {header!r}")
        has_time = len(cols) > 6 and cols[6] == "time"
        for lineno, line in enumerate(f, start=2):
            line = line.strip()
            if not line:
                continue
            parts = line.split(",")
            if len(parts) < 6:
                raise ValueError(f"{path}:{lineno}: expected {len(cols)} columns, got {len(parts)}")
            R = np.array([float(v) for v in parts[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in parts[5].split()], dtype=np.float64)
            if R.size != 9 or t.size != 3:
                raise ValueError(f"{path}:{lineno}: R needs 9 values and t 3 (got {R.size}, {t.size})")
            out.append(Estimate(
                scene_id=int(parts[0]), im_id=int(parts[1]), obj_id=int(parts[2]), score=float(parts[3]),
                R=R.reshape(3, 3), t=t, time=float(parts[6]) if has_time and len(parts) > 6 else -1.0,
            ))
    return out


def times_per_image(estimates: Iterable[Estimate]) -> dict[tuple[int, int], float]:
    """``{(scene_id, im_id): seconds}`` (the first row's time of each image)."""
    out: dict[tuple[int, int], float] = {}
    for e in estimates:
        out.setdefault((e.scene_id, e.im_id), e.time)
    return out


def group_by_image(estimates: Iterable[Estimate]) -> dict[tuple[int, int], list[Estimate]]:
    out: dict[tuple[int, int], list[Estimate]] = defaultdict(list)
    for e in estimates:
        out[(e.scene_id, e.im_id)].append(e)
    return dict(out)
