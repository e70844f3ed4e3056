"""`scatterdet serve`: its registration (add_parser), the flags made from ServiceSettings,
a bad bundle refused before anything listens, and the multi-worker factory."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from service import cli
from service.app import ENV_CONFIG, create_app_from_env
from service.inference import SERVICE_CPU_MEM_ARENA
from service.limits import ServiceSettings

ROOT = Path(__file__).resolve().parents[2]


def _serve_args(argv):
    parser = argparse.ArgumentParser(prog="scatterdet")
    sub = parser.add_subparsers(dest="command")
    cli.add_parser(sub)
    return parser.parse_args(["serve", *argv])


def test_serve_registers_with_safe_defaults():
    args = _serve_args([])
    assert args.run is cli.run
    assert args.host == "127.0.0.1" and args.port == 8000 and args.workers == 1
    defaults = ServiceSettings()
    for name, value in defaults.to_dict().items():
        assert getattr(args, name) == value


def test_every_setting_is_a_flag():
    args = _serve_args(["--max-concurrency", "2", "--queue", "0", "--timeout", "2.5",
                        "--max-body-bytes", "1000", "--warmup", "false", "--port", "9001"])
    assert (args.max_concurrency, args.queue, args.timeout) == (2, 0, 2.5)
    assert args.max_body_bytes == 1000 and args.warmup is False and args.port == 9001


def test_a_bad_bundle_stops_serve_before_it_listens(tmp_path):
    out = subprocess.run([sys.executable, "-m", "service.cli", "--bundle", str(tmp_path),
                          "--port", "1"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2
    assert "manifest.json" in out.stderr and "error" in out.stderr


def test_worker_factory_reads_its_config_from_the_environment(service_bundle, monkeypatch):
    config = {"bundle": str(service_bundle), "threads": 1, "providers": None,
              "settings": ServiceSettings(max_frames=5, warmup=False).to_dict()}
    monkeypatch.setenv(ENV_CONFIG, json.dumps(config))
    app = create_app_from_env()
    state = app.state.service
    assert state.settings.max_frames == 5 and state.bundle_verified
    assert state.detector.model_info["version"] == "test-1"
    # the server's sessions run without the arena, whatever the bundle says
    assert state.detector.session_settings.cpu_mem_arena is SERVICE_CPU_MEM_ARENA is False
    sessions = state.detector.pipeline.runner.sessions.values()
    assert not any(s.get_session_options().enable_cpu_mem_arena for s in sessions)


def test_single_worker_serve_builds_its_detector_with_the_service_settings(service_bundle,
                                                                         monkeypatch):
    import uvicorn

    served = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.update(app=app, **kw))
    args = _serve_args(["--bundle", str(service_bundle), "--threads", "1", "--warmup",
                        "false", "--port", "9002"])
    assert cli.run(args) == 0
    detector = served["app"].state.service.detector
    assert served["port"] == 9002
    assert detector.session_settings.cpu_mem_arena is SERVICE_CPU_MEM_ARENA
