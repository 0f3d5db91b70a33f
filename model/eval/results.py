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


_INT_FIELDS = ("scene_id", "im_id", "obj_id")


def _parse_row(path, lineno: int, parts: list[str], cols: list[str]) -> Estimate:
    """One data row -> Estimate; ValueError naming the file, line and field when a value is bad."""
    where = f"{path}:{lineno}"
    row = dict(zip(cols, parts))
    vals = {}
    for name in _INT_FIELDS:
        v = row[name].strip()
        try:
            vals[name] = int(v)
        except ValueError:
            raise ValueError(f"{where}: field {name!r} must be an integer, got {v!r}") from None
        if vals[name] < 0:
            raise ValueError(f"{where}: field {name!r} must be >= 0, got {v!r}")
    try:
        score = float(row["score"])
    except ValueError:
        raise ValueError(f"{where}: field 'score' must be a number, got {row['score'].strip()!r}") from None
    if not np.isfinite(score):
        raise ValueError(f"{where}: field 'score' must be finite, got {row['score'].strip()!r}")
    arrays = {}
    for name, n, unit in (("R", 9, "row-major rotation values"), ("t", 3, "translation values in mm")):
        text = row[name].strip()
        try:
            a = np.array([float(v) for v in text.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{where}: field {name!r} must be {n} {unit} separated by spaces, got {text!r}") from None
        if a.size != n:
            raise ValueError(f"{where}: field {name!r} must be {n} {unit} separated by spaces, got {a.size} values")
        if not np.isfinite(a).all():
            raise ValueError(f"{where}: field {name!r} has a value that is not finite ({text!r})")
        arrays[name] = a
    R = arrays["R"].reshape(3, 3)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-2) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: field 'R' is not a rotation matrix (R R^T != I or det < 0): {row['R'].strip()!r}")
    time = -1.0
    if "time" in row:
        try:
            time = float(row["time"])
        except ValueError:
            raise ValueError(f"{where}: field 'time' must be a number (seconds, -1 if unknown), "
                             f"got {row['time'].strip()!r}") from None
    return Estimate(scene_id=vals["scene_id"], im_id=vals["im_id"], obj_id=vals["obj_id"], score=score,
                    R=R, t=arrays["t"], time=time)


def read_results(path: str | os.PathLike, validate_name: bool = False, check_times: bool = False) -> list[Estimate]:
    """Read a BOP'19 results CSV (header required, ``time`` column optional -> -1).

    Every row is checked: the column count, integer ids, a finite score, 9 values that form a rotation
    (R R^T = I to 1e-2, det > 0) and 3 translation values; a bad row raises ValueError naming the
    file, the line and the field. ``check_times``: the rows of one image must carry the same time (to 1 ms, as the
    BOP toolkit requires), unless it is unknown (negative)."""
    path = Path(path)
    if validate_name:
        parse_result_filename(path)
    out = []
    first_line: dict[tuple[int, int], tuple[int, float]] = {}
    with open(path, encoding="utf-8-sig") as f:
        header = f.readline().strip().replace(" ", "")
        if not header:
            raise ValueError(f"{path}: empty file; a BOP results CSV starts with the header {HEADER}")
        cols = header.split(",")
        need = ["scene_id", "im_id", "obj_id", "score", "R", "t"]
        if cols[: len(need)] != need or cols[len(need):] not in ([], ["time"]):
            raise ValueError(f"{path}:1: header must be {HEADER} (time optional), got {header!r}")
        for lineno, line in enumerate(f, start=2):
            line = line.strip()
            if not line:
                continue
            parts = line.split(",")
            if len(parts) != len(cols):
                raise ValueError(f"{path}:{lineno}: expected {len(cols)} comma-separated fields "
                                 f"({','.join(cols)}), got {len(parts)}")
            e = _parse_row(path, lineno, parts, cols)
            k = (e.scene_id, e.im_id)
            if check_times and e.time >= 0:
                if k in first_line and abs(first_line[k][1] - e.time) > 1e-3:
                    raise ValueError(
                        f"{path}:{lineno}: field 'time' is {e.time:g} but line {first_line[k][0]} gives "
                        f"{first_line[k][1]:g} for the same image (scene {k[0]}, image {k[1]}); BOP wants "
                        "one time per image on all its rows")
                first_line.setdefault(k, (lineno, e.time))
            out.append(e)
    return out
