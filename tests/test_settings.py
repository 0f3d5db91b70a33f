"""Service settings from one place: every ServiceConfig field is a flag and a CRT6D_* variable."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

pytest.importorskip("pydantic_settings")

from crt6d.service import main  # noqa: E402
from crt6d.service.config import ServiceConfig  # noqa: E402


def test_every_field_has_a_flag_help_and_a_variable():
    parser = main.build_parser()
    flags = {a.dest: a for a in parser._actions if a.dest != "help"}
    assert set(flags) == set(ServiceConfig.model_fields)
    for name, field in ServiceConfig.model_fields.items():
        assert field.description, f"{name} has no description"
        a = flags[name]
        assert f"--{name.replace('_', '-')}" in a.option_strings
        assert field.description in a.help and main.env_name(name) in a.help
    text = parser.format_help()
    assert "--no-warmup" in text and "--no-channels-last" in text and "CRT6D_HTTP_PORT" in text


def test_flags_win_over_variables_over_defaults(monkeypatch):
    monkeypatch.setenv("CRT6D_MAX_BATCH_SIZE", "8")
    monkeypatch.setenv("CRT6D_HTTP_PORT", "18080")
    monkeypatch.setenv("CRT6D_CHANNELS_LAST", "false")
    monkeypatch.setenv("CRT6D_MAX_ITERATIONS", "2")
    monkeypatch.setenv("CRT6D_TOKEN", "not a server setting")  # the client's variable: ignored here
    cfg = main.config_from_args(main.build_parser().parse_args(["--http-port", "9000", "--no-warmup",
                                                                "--rotation-tolerance", "0.01"]))
    assert (cfg.http_port, cfg.max_batch_size, cfg.channels_last, cfg.max_iterations) == (9000, 8, False, 2)
    assert cfg.warmup is False and cfg.rotation_tolerance == 0.01
    assert cfg.grpc_max_message_bytes == ServiceConfig.model_fields["grpc_max_message_bytes"].default
    monkeypatch.setenv("CRT6D_MAX_QUEUE", "4")  # < max_batch_size 8: the validators see the variables too
    with pytest.raises(ValueError, match="max_queue"):
        main.config_from_args(main.build_parser().parse_args([]))


def test_invalid_setting_exits_2(monkeypatch, capsys):
    monkeypatch.setenv("CRT6D_MAX_DETECTIONS", "lots")
    assert main.main([]) == 2
    assert "max_detections" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_serve_reads_the_environment(tmp_path):
    """``CRT6D_HTTP_PORT=... CRT6D_MAX_BATCH_SIZE=... crt6d serve``: a real process honours the variables."""
    import httpx

    from crt6d.model.checkpoint import make_random_checkpoint

    ckpt = make_random_checkpoint(tmp_path / "tiny.safetensors", preset="tiny")
    http, grpc = _free_port(), _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CRT6D_")}
    env.update(CRT6D_HTTP_PORT=str(http), CRT6D_GRPC_PORT=str(grpc), CRT6D_MAX_BATCH_SIZE="8",
               CRT6D_HOST="127.0.0.1", CRT6D_DEVICE="cpu", CRT6D_CHECKPOINT=str(ckpt), CRT6D_TORCH_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "crt6d.client.cli", "serve"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        ready = False
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(f"http://127.0.0.1:{http}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                pass
            if ready:
                break
            time.sleep(0.3)
        assert ready, "server did not turn ready on CRT6D_HTTP_PORT"
        objs = httpx.get(f"http://127.0.0.1:{http}/v1/objects", timeout=5).json()
        assert objs["model"]["preset"] == "tiny"
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=30)
    line = next(ln for ln in out.splitlines() if "settings: " in ln)
    settings = json.loads(line.split("settings: ", 1)[1])
    assert settings["max_batch_size"] == 8 and settings["http_port"] == http
