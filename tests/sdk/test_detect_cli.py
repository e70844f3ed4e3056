"""`scatterdet detect`: the files it writes, its tables, its errors (exit 2, naming the path),
and the deployment path running with torch blocked.

The fixture bundle is a tiny random model exported once per session (torch builds it; what is
tested is torch-free), run on a tiny generated scene.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import trimesh

import sdk.cli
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
