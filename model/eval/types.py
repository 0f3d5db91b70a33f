"""The evaluation's shared records: what ``crt6d eval`` asks the model for (:class:`CropRequest`), what it
got (:class:`Predictions`) and the objects it scores with (:class:`ObjectData`). Used by
:mod:`.run`, :mod:`.scoring` and :mod:`.score`, which import this module and not each other's types.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CropRequest:
    """One crop to estimate: ``bbox`` (x, y, w, h) in full-image pixels; ``gt_id`` when the box came
    from that GT instance (then the estimate is paired with it for the ADD-type metrics)."""

    scene_id: int
    im_id: int
    obj_id: int
    bbox: tuple[float, float, float, float]
    score: float = 1.0
    gt_id: int | None = None
    init_R: np.ndarray | None = None  # refine-only start (eval --init-gt-noise): [3,3], t [3] mm
    init_t: np.ndarray | None = None


@dataclass
class ObjectData:
    """Per-object evaluation data (mm): model points [M,3], diameter, BOP-discretised symmetries."""

    obj_id: int
    name: str
    diameter: float
    points: np.ndarray
    symmetries: np.ndarray  # [S,4,4]

    @property
    def symmetric(self) -> bool:
        return len(self.symmetries) > 1


@dataclass
class Predictions:
    """R [N,T,3,3], t [N,T,3] for the N requests (T = iterations + 1); seconds per image. A crop that
    stopped refining early (``crt6d eval --until``) repeats its last pose up to T. ``confidence`` [N,T]
    (None without a verification head), ``iterations_run`` [N], ``stop_reason`` (N strings) and
    ``model_s`` (the network's time, all batches) come with the poses."""

    R: np.ndarray
    t: np.ndarray
    image_time: dict[tuple[int, int], float] = field(default_factory=dict)
    image_size: dict[tuple[int, int], tuple[int, int]] = field(default_factory=dict)  # (width, height)
    confidence: np.ndarray | None = None
    iterations_run: np.ndarray | None = None
    stop_reason: list[str] | None = None
    model_s: float = 0.0
