"""Fixtures of the service tests: a tiny random bundle exported once per session (the SMALL
config of tests/export), a generated scene, the multipart encoding of a scene, and a real
uvicorn server process on a free loopback port that cannot import torch.

The tests may use torch to build the bundle; the server process starts with
``sys.modules['torch'] = None`` (any ``import torch`` there fails) and is checked for a
loaded libtorch through /proc/<pid>/maps.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

# The server's limits in these tests: small, so that each can be crossed with little data.
SERVER_SETTINGS = {
    "max_body_bytes": 8 * 1024 * 1024,
    "max_file_bytes": 1024 * 1024,
    "max_cameras_bytes": 256 * 1024,
    "max_frames": 12,
    "max_image_pixels": 200_000,
    "max_total_pixels": 1_500_000,
    "max_boxes_per_frame": 16,
    "max_boxes_total": 64,
    "max_concurrency": 1,
    "queue": 2,
    "timeout": 60.0,
}

SERVER_BOOT = (
    "import sys\n"
    "sys.modules['torch'] = None  # the deployment path must never import torch\n"
    "from service.cli import main\n"
    "raise SystemExit(main(sys.argv[1:]))\n"
)

SCENE_SEED = 11


@pytest.fixture(scope="session")
def service_bundle(tmp_path_factory) -> Path:
    """A tiny random bundle like tests/conftest.py's, with the multi-view refinement on as in
    the shipped bundle (so that the ``refine`` field has something to switch off)."""
    from tests.conftest import SMALL, export_tiny_bundle
    from train.config import ModelConfig

    return export_tiny_bundle(tmp_path_factory.mktemp("service_bundle"),
                              ModelConfig(**SMALL, refine={}))


@pytest.fixture(scope="session")
def scene():
    """A generated scene: 6 frames of 160x120 with 2D boxes."""
    from synth.generate import generate_scene

    return generate_scene(SCENE_SEED, frames=6, size=(160, 120), scene_points=0)


def encode_image(image: np.ndarray, fmt: str = "png") -> bytes:
    """(H, W, 3) uint8 RGB as PNG or JPEG bytes."""
    params = [cv2.IMWRITE_JPEG_QUALITY, 92] if fmt == "jpg" else []
    ok, buf = cv2.imencode(f".{fmt}", np.ascontiguousarray(image[:, :, ::-1]), params)
    assert ok
    return buf.tobytes()


def camera_of(frame) -> dict[str, Any]:
    return {"K": frame.K.tolist(), "pose": frame.pose.tolist(),
            "boxes2d": [{"label": b.label, "bbox": [float(v) for v in b.bbox],
                         "score": float(b.score)} for b in frame.boxes2d or ()]}


@dataclass
class SceneRequest:
    """A scene as the multipart parts of POST /detect: images (bytes) and cameras (dicts)."""

    images: list[bytes]
    cameras: list[dict[str, Any]]
    fmt: str = "png"

    def files(self) -> list[tuple[str, tuple[str, bytes, str]]]:
        mime = "image/jpeg" if self.fmt == "jpg" else "image/png"
        return [("frames", (f"{i}.{self.fmt}", data, mime)) for i, data in enumerate(self.images)]

    def data(self, **fields: Any) -> dict[str, str]:
        return {"cameras": json.dumps(self.cameras), **{k: str(v) for k, v in fields.items()}}


def scene_request(scene, fmt: str = "png") -> SceneRequest:
    return SceneRequest([encode_image(f.image, fmt) for f in scene.frames],
                        [camera_of(f) for f in scene.frames], fmt)


@pytest.fixture(scope="session")
def svc():
    """Helpers of the service tests (pytest's importlib mode lets tests import no conftest):
    settings (SERVER_SETTINGS), encode_image, scene_request, start_server, stop_server."""
    return SimpleNamespace(settings=dict(SERVER_SETTINGS), encode_image=encode_image,
                           scene_request=scene_request, start_server=start_server,
                           stop_server=stop_server)


@pytest.fixture
def request_of(scene):
    """scene_request(scene, fmt): a fresh (mutable) request of the generated scene."""
    return lambda fmt="png": scene_request(scene, fmt)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProcess:
    proc: subprocess.Popen
    base_url: str
    port: int
    log_path: Path
    settings: dict[str, Any]

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def start_server(bundle: Path, log_path: Path, settings: dict[str, Any],
                 ready_timeout: float = 180.0) -> ServerProcess:
    port = free_port()
    args = ["--bundle", str(bundle), "--host", "127.0.0.1", "--port", str(port),
            "--log-level", "warning", "--no-access-log"]
    for name, value in settings.items():
        args += [f"--{name.replace('_', '-')}", str(value)]
    log = open(log_path, "wb")  # noqa: SIM115 - closed with the process
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-c", SERVER_BOOT, *args], cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, env=env)
    log.close()
    server = ServerProcess(proc, f"http://127.0.0.1:{port}", port, log_path, dict(settings))
    deadline = time.monotonic() + ready_timeout
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{server.log()}")
        try:
            r = httpx.get(server.base_url + "/readyz", timeout=2.0)
            if r.status_code == 200:
                return server
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            stop_server(server)
            raise RuntimeError(f"server not ready after {ready_timeout} s:\n{server.log()}")
        time.sleep(0.2)


def stop_server(server: ServerProcess) -> None:
    if server.proc.poll() is None:
        server.proc.terminate()
        try:
            server.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            server.proc.wait(timeout=10)


@pytest.fixture(scope="session")
def server(service_bundle, tmp_path_factory):
    """A real uvicorn process serving the tiny bundle with SERVER_SETTINGS, ready."""
    log_path = tmp_path_factory.mktemp("server") / "server.log"
    proc = start_server(service_bundle, log_path, SERVER_SETTINGS)
    try:
        yield proc
    finally:
        stop_server(proc)


@pytest.fixture
def client(server):
    with httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        yield c


@pytest.fixture(scope="session")
def local_detector(service_bundle):
    """The same bundle loaded in the test process (the reference for round trips)."""
    from sdk.detector import Detector

    return Detector(service_bundle)
