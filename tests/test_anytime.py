"""Anytime refinement (``until`` = all / converged / deadline): the network's StopRule and the inference
core's per-crop stopping, on a random-weight ``tiny`` model in fp32 (exact comparisons)."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from crt6d.model.checkpoint import make_random_checkpoint  # noqa: E402
from crt6d.model.inference import InferenceCore  # noqa: E402
from crt6d.model.network import STOP_CONVERGED, STOP_DEADLINE, STOP_MAX_ITERATIONS, StopRule  # noqa: E402


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    torch.set_num_threads(1)
    path = make_random_checkpoint(tmp_path_factory.mktemp("any") / "tiny.safetensors", preset="tiny", seed=3)
    c, _ = InferenceCore.from_checkpoint(path, device="cpu", precision="fp32")
    return c


@pytest.fixture(scope="module")
def crops(core):
    rng = np.random.default_rng(0)
    out = core.dummy_inputs(6)
    for c in out:
        c.crop = rng.integers(0, 255, c.crop.shape, dtype=np.uint8)
    return out


def _with(crops, **kw):
    out = [copy.copy(c) for c in crops]
    for c in out:
        for k, v in kw.items():
            setattr(c, k, v)
    return out


def _decode(core, crops, stop=None, n_iter=None):
    with torch.inference_mode():
        feats = core.encode(core.pack([c.crop for c in crops]))
        idx = torch.tensor([c.obj_idx for c in crops])
        return core.decode(feats, idx, core._tensor([c.box for c in crops]), core._tensor([c.K for c in crops]),
                           n_iter=n_iter, stop=stop)


def test_all_is_the_plain_cascade(core, crops):
    fresh = _with(crops, init_R=None, init_t=None)
    outs, _ = core.run(fresh)
    plain = _decode(core, fresh)
    for i, o in enumerate(outs):
        assert o.iterations_run == core.n_refiners and o.stop_reason == "max_iterations"
        assert np.array_equal(o.R, plain.R[i].numpy().astype(np.float64))
        assert o.confidence is None  # no verification head


def test_stop_rule_converged_deadline_and_max_iter(core, crops):
    fresh = _with(crops, init_R=None, init_t=None)
    full = _decode(core, fresh)
    B, n = len(fresh), core.n_refiners
    big, never = torch.full((B,), 1e9), torch.full((B,), float("nan"))
    mixed_deg = torch.tensor([1e9, float("nan")] * (B // 2))
    calls = []
    stop = StopRule(max_iter=torch.tensor([n, n, n, n, 1, 0]), min_deg=mixed_deg, min_mm=big,
                    before_step=lambda i, rows: (rows == 3) if i == 1 else None,
                    on_stop=lambda rows, out: calls.append((rows.tolist(), out.R.shape, out.n_run.tolist())))
    out = _decode(core, fresh, stop)
    assert out.R.shape == full.R.shape  # padded to T with the last pose
    assert out.n_run.tolist() == [1, n, 1, 1, 1, 0]
    assert out.stop_code.tolist() == [STOP_CONVERGED, STOP_MAX_ITERATIONS, STOP_CONVERGED, STOP_DEADLINE,
                                      STOP_MAX_ITERATIONS, STOP_MAX_ITERATIONS]
    for i, k in enumerate(out.n_run.tolist()):
        assert torch.allclose(out.R[i, : k + 1], full.R[i, : k + 1], atol=1e-5)
        assert torch.equal(out.R[i, k:], out.R[i, k:k + 1].expand_as(out.R[i, k:]))  # stays at its last pose
    # row 5 (max 0) stops before step 0, rows 0, 2, 3 (converged / deadline) and 4 (max 1) before step 1
    assert calls[0][0] == [5] and calls[0][2] == [0]
    assert sorted(calls[1][0]) == [0, 2, 3, 4] and calls[1][1][1] == 2


def test_every_crop_stopping_early_pads_the_trajectory(core, crops):
    fresh = _with(crops, init_R=None, init_t=None)
    B = len(fresh)
    out = _decode(core, fresh, StopRule(min_deg=torch.full((B,), 1e9), min_mm=torch.full((B,), 1e9)))
    assert out.n_run.tolist() == [1] * B and out.R.shape[1] == core.n_refiners + 1
    assert (out.stop_code == STOP_CONVERGED).all()


def test_core_until_modes(core, crops):
    base, _ = core.run(crops)
    conv, _ = core.run(_with(crops, until="converged", min_update_deg=1e9, min_update_mm=1e9))
    assert [o.iterations_run for o in conv] == [1] * len(crops)
    assert {o.stop_reason for o in conv} == {"converged"}
    for a, b in zip(base, conv):
        assert b.R.shape == (2, 3, 3) and np.allclose(a.R[:2], b.R, atol=1e-5)
    still, _ = core.run(_with(crops, until="converged", min_update_deg=0.0, min_update_mm=0.0))
    assert [o.iterations_run for o in still] == [core.n_refiners] * len(crops)
    assert {o.stop_reason for o in still} == {"max_iterations"}
    late = _with(crops, until="deadline")
    for j, c in enumerate(late):
        c.refine_deadline = time.monotonic() - 1.0 if j % 2 else None  # odd ones are out of time
    dl, _ = core.run(late)
    assert [o.iterations_run for o in dl] == [core.n_refiners, 0] * (len(crops) // 2)
    assert [o.stop_reason for o in dl] == ["max_iterations", "deadline"] * (len(crops) // 2)
    for a, b in zip(base, dl):
        assert np.allclose(a.R[: len(b.R)], b.R, atol=1e-5)


def test_deadline_uses_the_measured_step_time(core, crops):
    """A step predicted to end after the deadline does not start: with a first step estimated at 10 s and
    5 s left, no crop refines; with 60 s left all do."""
    saved = core._first_step_s
    try:
        core._first_step_s = 10.0
        soon, _ = core.run(_with(crops, until="deadline", refine_deadline=time.monotonic() + 5.0))
        assert {o.iterations_run for o in soon} == {0} and {o.stop_reason for o in soon} == {"deadline"}
        later, _ = core.run(_with(crops, until="deadline", refine_deadline=time.monotonic() + 60.0))
        assert {o.iterations_run for o in later} == {core.n_refiners}
    finally:
        core._first_step_s = saved


def test_early_results_leave_before_the_batch_ends(core, crops):
    mixed = [copy.copy(c) for c in crops]
    for j, c in enumerate(mixed):
        c.until, c.min_update_deg, c.min_update_mm = ("converged", 1e9, 1e9) if j < 3 else ("all", 0.0, 0.0)
    seen = {}
    with torch.inference_mode():
        packed = (core.pack([c.crop for c in mixed]), torch.tensor([c.obj_idx for c in mixed]),
                  core._tensor([c.box for c in mixed]), core._tensor([c.K for c in mixed]))
    outs, _ = core.run_packed(mixed, *packed, on_done=lambda i, o: seen.setdefault(i, o))
    assert sorted(seen) == [0, 1, 2]  # the converged crops of both start-mode groups, handed over early
    for i, o in seen.items():
        assert o.iterations_run == 1 and o.stop_reason == "converged"
        assert np.array_equal(o.R, outs[i].R)
    assert [o.iterations_run for o in outs[3:]] == [core.n_refiners] * 3


def test_batcher_hands_over_a_stopped_crop_before_the_batch_ends():
    """``early_results``: the crop that ``compute`` delivers early resolves while the batch still runs."""
    import asyncio
    import threading

    from crt6d.service.batcher import Batcher
    from crt6d.service.schemas import CropJob

    release = threading.Event()

    def compute(jobs, deliver):
        deliver(0, "early")
        assert release.wait(30)
        return ["early", "late"]

    async def main():
        b = Batcher(prepare=lambda jobs: jobs, compute=compute, max_batch_size=2, max_delay_s=0.0, max_queue=4,
                    early_results=True)
        b.start()
        try:
            jobs = [CropJob(crop=np.zeros((4, 4, 3), np.uint8), obj_idx=0, box=np.zeros(3), K=np.eye(3), n_iter=1)
                    for _ in range(2)]
            first, second = b.submit(jobs)
            assert await asyncio.wait_for(first, 30) == "early"
            assert not second.done()  # the batch is still running
            release.set()
            assert await asyncio.wait_for(second, 30) == "late"
        finally:
            release.set()
            await asyncio.to_thread(b.stop, 10.0)

    asyncio.run(main())
