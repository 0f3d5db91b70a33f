"""The README's "Your own objects" walk-through stays true: its bash block runs as written, at tiny sizes, on
two meshes of the test's own in the BOP models layout (a box whose faces differ in colour, so without
symmetry, and a can with a continuous symmetry about z), with the ``models_info.json`` written by the
snippet of docs/own-objects.md. It renders a training and a test split, trains the tiny preset, evaluates,
serves the checkpoint (a ``crt6d serve`` process on free loopback ports) and calls it with the README's
``crt6d predict`` line over REST, then with the Python client over gRPC.

How the README's commands are made tiny (nothing else of them changes):

* the values of the size options in SIZES are replaced (fewer scenes, images and steps);
* each command gets the options of FAST appended: smaller renders, one process and one torch thread,
  no progress bars, no AR_VSD and no second evaluation pass, JSON output for the checks;
* ``crt6d serve`` also gets ``--host 127.0.0.1`` and two free ports, ``crt6d predict`` the matching
  ``--server``; the README's shell line that waits for ``/readyz`` is done here by polling that port.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO

pytest.importorskip("torch")
pytest.importorskip("moderngl")
pytest.importorskip("pybullet")
pytest.importorskip("fastapi")
httpx = pytest.importorskip("httpx")

HEADING = "## Your own objects"
SNIPPET_DOC = REPO / "docs" / "own-objects.md"
SIZES = {"--scenes": "1", "--images-per-scene": "2", "--iters": "2"}
FAST = {
    "synth": ["--width", "320", "--height", "240", "--workers", "1", "--no-progress"],
    "train": ["--batch", "4", "--workers", "0", "--threads", "1", "--amp", "off", "--quiet"],
    "eval": ["--threads", "1", "--batch", "4", "--no-vsd", "--no-hold", "--no-progress", "--json"],
    "serve": ["--device", "cpu", "--torch-threads", "1", "--grace-s", "2"],
    "predict": ["--json"],
}
STEPS = ["synth", "synth", "train", "eval", "serve", "wait", "predict"]


def _section(text: str, heading: str) -> str:
    start = text.index(f"\n{heading}\n")
    nxt = re.search(r"\n#{1,%d} " % heading.count("#"), text[start + 1:])
    return text[start:start + 1 + nxt.start()] if nxt else text[start:]


def readme_commands() -> list[tuple[list[str], bool]]:
    """``(argv, background)`` for each line of the first bash block of the README's section: continuation
    lines joined, comments dropped, a trailing ``&`` taken off and reported."""
    section = _section((REPO / "README.md").read_text(), HEADING)
    m = re.search(r"```bash\n(.*?)```", section, re.S)
    assert m, f"README.md: no bash block under {HEADING!r}"
    out = []
    for line in m.group(1).replace("\\\n", " ").splitlines():
        argv = shlex.split(line, comments=True)
        if not argv:
            continue
        background = argv[-1] == "&"
        out.append((argv[:-1] if background else argv, background))
    return out


def tiny(argv: list[str]) -> list[str]:
    argv = list(argv)
    for i, a in enumerate(argv[:-1]):
        if a in SIZES:
            argv[i + 1] = SIZES[a]
    return argv + FAST[argv[1]]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_meshes(models: Path) -> None:
    """obj 3: a 100 x 60 x 40 mm box, each face its own colour; obj 7: a can 60 mm across, 100 mm high,
    red below and white above, dark lid (round about z, not symmetric top to bottom)."""
    from crt6d.model.data.mesh import write_ply
    from crt6d.model.data.procedural import box_mesh, lathe_mesh

    faces = np.array([[200, 40, 40], [40, 170, 60], [40, 70, 200], [230, 200, 40], [230, 120, 30],
                      [150, 60, 170]]) / 255.0

    def box_colour(p, n):
        axis = np.argmax(np.abs(n), 1)
        return faces[2 * axis + (n[np.arange(len(n)), axis] > 0)]

    def can_colour(p, n):
        col = np.where((p[:, 2] > 10)[:, None], [0.9, 0.9, 0.85], [0.75, 0.1, 0.1])
        col[n[:, 2] > 0.9] = [0.2, 0.2, 0.25]
        return col

    models.mkdir()
    write_ply(models / "obj_000003.ply", box_mesh((100.0, 60.0, 40.0), step=10.0, colour=box_colour))
    write_ply(models / "obj_000007.ply", lathe_mesh([(0, -50), (30, -50), (30, 50), (0, 50)], n_seg=32, step=10.0,
                                                    colour=can_colour))


def test_readme_walkthrough_for_own_objects(tmp_path, monkeypatch, capsys):
    from crt6d.client import Camera, EstimateRequest, connect
    from crt6d.client._cli_io import load_detection_table
    from crt6d.client.cli import main as crt6d
    from crt6d.client.predict import image_detections
    from crt6d.model.checkpoint import load_checkpoint
    from crt6d.model.eval import results

    commands = readme_commands()
    steps = [argv[1] if argv[0] == "crt6d" else "wait" for argv, _ in commands]
    assert steps == STEPS, commands
    assert [bg for _, bg in commands] == [s == "serve" for s in STEPS]
    wait = " ".join(commands[STEPS.index("wait")][0])
    assert "/readyz" in wait and "localhost:8080" in wait, wait  # the default REST port of crt6d serve
    commands = [c for c, step in zip(commands, STEPS) if step != "wait"]
    monkeypatch.chdir(tmp_path)

    # the meshes, then models_info.json from the documented snippet, run as written
    models = Path(re.search(r"--models (\S+)", " ".join(commands[0][0])).group(1))
    write_meshes(tmp_path / models)
    snippet = re.search(r"```python\n(.*?)```", _section(SNIPPET_DOC.read_text(), "## models_info.json"), re.S)
    assert snippet, "docs/own-objects.md: no python block under '## models_info.json'"
    exec(compile(snippet.group(1), str(SNIPPET_DOC), "exec"), {"__name__": "own_objects_snippet"})
    info = json.loads((models / "models_info.json").read_text())
    assert sorted(info) == ["3", "7"]
    assert info["3"]["diameter"] == pytest.approx(float(np.linalg.norm([100, 60, 40])), abs=1e-3)
    assert "symmetries_continuous" in info["7"] and "symmetries_continuous" not in info["3"]

    # render, train, evaluate: in this process, as `crt6d ...` would run them
    synth_train, synth_test, train, evaluate, serve, predict = (tiny(argv) for argv, _ in commands)
    for argv in (synth_train, synth_test, train):
        assert crt6d(argv[1:]) == 0, argv
    run_dir = Path(train[train.index("--out") + 1])
    ckpt = load_checkpoint(run_dir / "model.safetensors")
    assert ckpt.objects.obj_ids == [3, 7]
    assert not ckpt.objects.is_symmetric(0) and ckpt.objects.is_symmetric(1)
    assert ckpt.objects.diameters[0] == pytest.approx(info["3"]["diameter"], rel=1e-5)
    assert len((run_dir / "log.csv").read_text().strip().splitlines()) >= 2  # header + the logged steps

    capsys.readouterr()
    assert crt6d(evaluate[1:]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_images"] == 2 and summary["n_estimates"] == summary["targets"]["n_valid_gt"] > 0
    assert sorted(summary["iterations"]) == ["0", "1", "2", "3"]
    for it in summary["iterations"].values():
        assert 0.0 <= it["overall"]["add_s_0.1d"] <= 100.0 and 0.0 <= it["overall"]["ar_mssd"] <= 100.0
    estimates = results.read_results(evaluate[evaluate.index("--out") + 1], validate_name=True)
    assert len(estimates) == summary["n_estimates"] and {e.obj_id for e in estimates} <= {3, 7}

    # serve the checkpoint, call it with the README's predict line (REST), then over gRPC
    http_port, grpc_port = _free_port(), _free_port()
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "crt6d.client.cli", *serve[1:], "--host", "127.0.0.1",
                             "--http-port", str(http_port), "--grpc-port", str(grpc_port)],
                            stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        url = f"http://127.0.0.1:{http_port}"
        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, "crt6d serve was not ready in 240 s"
            time.sleep(0.5)
        objects = httpx.get(f"{url}/v1/objects", timeout=10).json()
        assert sorted(o["obj_id"] for o in objects["objects"]) == [3, 7]

        image = Path(predict[predict.index("--image") + 1])
        dets = image_detections(load_detection_table(predict[predict.index("--detections") + 1]), image.stem, "")
        assert dets, "the README's test image has no visible object at these sizes"
        capsys.readouterr()
        assert crt6d([*predict[1:], "--server", url]) == 0
        rest = json.loads(capsys.readouterr().out)
        assert [p["obj_id"] for p in rest["poses"]] == [d.obj_id for d in dets]
        for p in rest["poses"]:
            assert np.isfinite(p["R"]).all() and np.isfinite(p["t"]).all() and p["t"][2] > 0
        assert Path(predict[predict.index("--out") + 1]).stat().st_size > 0  # the overlay

        camera = json.loads(Path(predict[predict.index("--camera") + 1]).read_text())[str(int(image.stem))]
        request = EstimateRequest(image=image.read_bytes(), camera=Camera(np.reshape(camera["cam_K"], (3, 3))),
                                  detections=tuple(dets))
        with connect(f"grpc://127.0.0.1:{grpc_port}", timeout=60.0) as client:
            grpc = client.estimate(request)
        assert [p.obj_id for p in grpc.poses] == [p["obj_id"] for p in rest["poses"]]
        for g, r in zip(grpc.poses, rest["poses"]):
            np.testing.assert_allclose(g.t, r["t"], rtol=1e-3, atol=0.5)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
        log.close()
