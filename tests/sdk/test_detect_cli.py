"""`scatterdet detect`: the files it writes, its tables, its errors (exit 2, naming the path),
and the deployment path running with torch blocked.

The fixture bundle is a tiny random model exported once per session (torch builds it; what is
tested is torch-free), run on a tiny generated scene; the --detector2d cases run the shipped
bundle with a tiny ONNX 2D detector (tests/conftest.py) on a scene without 2D boxes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

import sdk.cli
from runtime.scene import read_scene
from sdk.detector import default_bundle_path

ROOT = Path(__file__).resolve().parents[2]
DETECT = ("sdk.detect_cli", "detect")
SCENE_SIZE = (160, 120)  # (width, height) of the generated frames
OUTPUTS = ("detections.json", "points.ply", "scene.glb", "overview.png")


@pytest.fixture(scope="module")
def bundle_dir(tiny_bundle):
    return tiny_bundle


@pytest.fixture(scope="module")
def scene_dir(tiny_scene_dir):
    return tiny_scene_dir


@pytest.fixture
def main():
    """sdk.cli.main, which must list the detect subcommand."""
    assert DETECT in sdk.cli._COMMANDS
    return sdk.cli.main


def test_detect_writes_every_file_and_exits_0(main, bundle_dir, scene_dir, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["detect", str(scene_dir), "--out", str(out), "--bundle", str(bundle_dir),
               "--score-threshold", "0", "--threads", "1", "--providers", "cpu"])
    assert rc == 0
    for name in OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    data = json.loads((out / "detections.json").read_text())
    assert data["used_2d_boxes"] is True and data["detections"]
    frames = sorted(int(p.stem) for p in (out / "frames").glob("*.png"))
    assert frames == sorted(data["keyframes"])
    img = cv2.imread(str(out / "frames" / f"{frames[0]}.png"))
    assert img.shape == (SCENE_SIZE[1], SCENE_SIZE[0], 3)
    glb = trimesh.load(out / "scene.glb")
    assert len(glb.geometry) == 1 + len(data["detections"])
    printed = capsys.readouterr().out
    first = data["detections"][0]
    assert "label" in printed and "yaw" in printed and first["label"] in printed
    assert f"{first['score']:6.3f}" in printed
    for stage in data["timings_ms"]:
        assert stage in printed
    assert "detections.json" in printed


def test_detect_options_reach_the_detector(main, bundle_dir, scene_dir, tmp_path):
    out = tmp_path / "out"
    rc = main(["detect", str(scene_dir), "--out", str(out), "--bundle", str(bundle_dir),
               "--no-2d-boxes", "--frames", "3", "--score-threshold", "0.99"])
    assert rc == 0
    data = json.loads((out / "detections.json").read_text())
    assert data["used_2d_boxes"] is False
    assert len(data["keyframes"]) == 3 and len(list((out / "frames").glob("*.png"))) == 3
    assert all(d["score"] >= 0.99 for d in data["detections"])
    assert "multiview_depth" in data["timings_ms"]  # the bundle's plane sweep ran
    rc = main(["detect", str(scene_dir), "--out", str(out), "--bundle", str(bundle_dir),
               "--monocular-depth", "--frames", "3"])
    assert rc == 0
    assert "multiview_depth" not in json.loads((out / "detections.json").read_text())[
        "timings_ms"]


def test_detect_reports_a_missing_bundle_with_exit_2(main, scene_dir, tmp_path, capsys):
    missing = tmp_path / "no_such_bundle"
    rc = main(["detect", str(scene_dir), "--out", str(tmp_path / "out"), "--bundle",
               str(missing)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "scatterdet detect: error:" in err and str(missing) in err


def test_detect_without_bundle_uses_the_shipped_one(main, scene_dir, tmp_path, capsys):
    rc = main(["detect", str(scene_dir), "--out", str(tmp_path / "out"), "--frames", "2"])
    if (default_bundle_path() / "manifest.json").is_file():
        assert rc == 0
    else:
        assert rc == 2
        assert str(default_bundle_path()) in capsys.readouterr().err


@pytest.mark.parametrize("case", ["missing", "empty"])
def test_detect_reports_a_bad_scene_with_exit_2(main, bundle_dir, tmp_path, capsys, case):
    scene = tmp_path / "scene"
    if case == "empty":
        scene.mkdir()
    rc = main(["detect", str(scene), "--out", str(tmp_path / "out"), "--bundle",
               str(bundle_dir)])
    assert rc == 2
    assert str(scene) in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag, value, says", [("--frames", "0", "--frames"),
                                               ("--score-threshold", "1.5", "--score-threshold"),
                                               ("--providers", "nosuch", "nosuch")])
def test_detect_reports_bad_options_with_exit_2(main, bundle_dir, scene_dir, tmp_path, capsys,
                                                flag, value, says):
    rc = main(["detect", str(scene_dir), "--out", str(tmp_path / "out"), "--bundle",
               str(bundle_dir), flag, value])
    assert rc == 2
    assert says in capsys.readouterr().err


def test_detect_refuses_an_out_path_that_is_a_file(main, bundle_dir, scene_dir, tmp_path, capsys):
    out = tmp_path / "out.txt"
    out.write_text("not a folder")
    rc = main(["detect", str(scene_dir), "--out", str(out), "--bundle", str(bundle_dir)])
    assert rc == 2
    assert str(out) in capsys.readouterr().err


def _share_inside(points: np.ndarray, scene_dir: Path, bbox, margin_px: float = 4.0) -> float:
    """The share of points (P, 3) world frame that project into ``bbox`` (pixels, widened by
    margin_px) of at least one frame of the scene, in front of its camera."""
    scene = read_scene(scene_dir)
    x0, y0, x1, y1 = np.asarray(bbox, dtype=np.float64) + [-margin_px, -margin_px,
                                                           margin_px, margin_px]
    inside = np.zeros(len(points), bool)
    for f in scene.frames:
        world_to_cam = np.linalg.inv(f.pose)
        cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]  # (P, 3) camera frame, m
        uv = cam @ f.K.T
        uv = uv[:, :2] / np.maximum(uv[:, 2:3], 1e-9)  # (P, 2) pixels
        inside |= ((cam[:, 2] > 0) & (uv[:, 0] >= x0) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0)
                   & (uv[:, 1] <= y1))
    return float(inside.mean()) if len(points) else 0.0


def test_detect_with_an_onnx_detector2d_scatters_inside_its_boxes(
        main, scene_without_boxes2d, chair_detector2d, tmp_path, capsys):
    chairs = chair_detector2d
    common = ["--bundle", str(default_bundle_path()), "--threads", "1"]
    out = tmp_path / "user"
    rc = main(["detect", str(scene_without_boxes2d), "--out", str(out), *common,
               "--detector2d", str(chairs.path), "--detector2d-classes", "coco",
               "--detector2d-threshold", "0.5"])
    assert rc == 0
    data = json.loads((out / "detections.json").read_text())
    assert data["box_source"] == "user" and data["used_2d_boxes"] is True
    assert sorted(data["boxes2d"]) == sorted(str(k) for k in data["keyframes"])
    for boxes in data["boxes2d"].values():
        assert [(b["label"], b["bbox"], b["score"]) for b in boxes] == [
            (chairs.label, list(chairs.bbox), chairs.score)]
    printed = capsys.readouterr().out
    assert "inside the 2D boxes of your 2D detector" in printed
    assert f"2D boxes: user ({chairs.path.name}), {len(data['keyframes'])} found" in printed
    points = np.asarray(trimesh.load(out / "points.ply").vertices)
    assert len(points) and _share_inside(points, scene_without_boxes2d, chairs.bbox) == 1.0

    # the same scene with no 2D detector: whole images, many points outside the box
    rc = main(["detect", str(scene_without_boxes2d), "--out", str(tmp_path / "none"), *common,
               "--detector2d", "none"])
    assert rc == 0
    data = json.loads((tmp_path / "none" / "detections.json").read_text())
    assert data["box_source"] == "none" and "boxes2d" not in data
    assert "2D boxes: none" in capsys.readouterr().out
    points = np.asarray(trimesh.load(tmp_path / "none" / "points.ply").vertices)
    assert _share_inside(points, scene_without_boxes2d, chairs.bbox) < 0.9


@pytest.mark.parametrize("argv, says", [
    (["--detector2d", "/nowhere/d.onnx"], "--detector2d /nowhere/d.onnx: no such file"),
    (["--detector2d-threshold", "0.5"], "--detector2d-threshold configures a 2D detector"),
    (["--detector2d", "{not_onnx}"], "--detector2d: detector2d model"),
])
def test_detect_reports_bad_detector2d_flags_with_exit_2(main, scene_without_boxes2d, tmp_path,
                                                         capsys, argv, says):
    not_onnx = tmp_path / "d.onnx"
    not_onnx.write_text("not a model")
    argv = [a.replace("{not_onnx}", str(not_onnx)) for a in argv]
    rc = main(["detect", str(scene_without_boxes2d), "--out", str(tmp_path / "out"), *argv])
    assert rc == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# Blocks torch (any `import torch` raises ImportError), then runs `scatterdet detect`.
_NO_TORCH = """
import sys
sys.modules["torch"] = None
try:
    import torch  # noqa: F401
except ImportError:
    pass
else:
    sys.exit("torch was importable")
import sdk.cli as cli
if ("sdk.detect_cli", "detect") not in cli._COMMANDS:
    cli._COMMANDS = (*cli._COMMANDS, ("sdk.detect_cli", "detect"))
code = cli.main(sys.argv[1:])
loaded = sorted(m for m, v in sys.modules.items() if v is not None
                and (m == "torch" or m.startswith("torch.")))
print("torch modules:", loaded)
sys.exit(code)
"""


def test_detect_runs_with_torch_blocked(bundle_dir, scene_dir, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-c", _NO_TORCH, "detect", str(scene_dir), "--out", str(out),
         "--bundle", str(bundle_dir)],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "torch modules: []" in proc.stdout
    assert json.loads((out / "detections.json").read_text())["keyframes"]
    for name in OUTPUTS:
        assert (out / name).is_file(), name
