"""Detector.detect(..., meshes=True): meshes placed by their boxes, in the GLB export and
POST /detect (meshes=true); bundles without the reconstruction branch refuse clearly."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from runtime.bundle import BundleError
from runtime.meshing import world_to_unit
from sdk.detector import Detector
from sdk.io import scene_glb_bytes


@pytest.fixture(scope="module")
def result(recon_bundle, recon_scene):
    return Detector(recon_bundle).detect(list(recon_scene.frames), meshes=True,
                                         score_threshold=0.0)


def test_meshes_are_placed_inside_their_boxes(result):
    assert result.detections and result.meshes is not None
    assert result.shape_codes is not None and len(result.shape_codes) == len(result.detections)
    assert result.meshes, "the random decoder should give some surfaces"
    for i, mesh in result.meshes.items():
        unit = world_to_unit(np.asarray(mesh.vertices), result.detections[i].box)
        assert np.abs(unit).max() <= 0.5 + 0.05 + 1e-4  # the grid's margin at most
    assert "meshes" in result.timings


def test_glb_export_carries_the_meshes(result):
    glb = trimesh.load(io.BytesIO(scene_glb_bytes(result)), file_type="glb")
    names = [n for n in glb.geometry if n.startswith("mesh_")]
    assert len(names) == len(result.meshes)


def test_without_meshes_nothing_is_decoded(recon_bundle, recon_scene):
    res = Detector(recon_bundle).detect(list(recon_scene.frames), score_threshold=0.0)
    assert res.meshes is None and res.shape_codes is not None


def test_bundle_without_reconstruction_refuses_meshes_clearly(tiny_bundle, recon_scene):
    det = Detector(tiny_bundle)
    assert not det.has_reconstruction
    with pytest.raises(BundleError, match="no reconstruction|has none"):
        det.detect(list(recon_scene.frames), meshes=True)
    res = det.detect(list(recon_scene.frames))  # and detection works as before
    assert res.shape_codes is None and res.meshes is None
    with pytest.raises(BundleError, match="no reconstruction"):
        det.pipeline.meshes(np.zeros((1, 4), np.float32), np.zeros((1, 7)))


def _post(client, scene, accept: str, **fields):
    import json

    import cv2

    files = []
    for i, f in enumerate(scene.frames):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(f.image[:, :, ::-1]))
        files.append(("frames", (f"{i}.png", buf.tobytes(), "image/png")))
    cams = [{"K": f.K.tolist(), "pose": f.pose.tolist(),
             "boxes2d": [{"label": b.label, "bbox": [float(v) for v in b.bbox]}
                         for b in f.boxes2d or ()]} for f in scene.frames]
    data = {"cameras": json.dumps(cams), **{k: str(v) for k, v in fields.items()}}
    return client.post("/detect", files=files, data=data, headers={"Accept": accept})


def test_service_returns_meshes_in_the_glb(recon_bundle, tiny_bundle, recon_scene):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.limits import ServiceSettings

    glb = "model/gltf-binary"
    app = create_app(Detector(recon_bundle), ServiceSettings(warmup=False))
    with TestClient(app) as client:
        r = _post(client, recon_scene, glb, meshes="true", score_threshold=0.0)
        assert r.status_code == 200, r.text
        scene = trimesh.load(io.BytesIO(r.content), file_type="glb")
        assert any(n.startswith("mesh_") for n in scene.geometry)
        plain = _post(client, recon_scene, glb, score_threshold=0.0)
        assert plain.status_code == 200
        assert not any(n.startswith("mesh_") for n in
                       trimesh.load(io.BytesIO(plain.content), file_type="glb").geometry)
        r = _post(client, recon_scene, "application/json", meshes="true")
        assert r.status_code == 422 and r.json()["field"] == "meshes"
    with TestClient(create_app(Detector(tiny_bundle), ServiceSettings(warmup=False))) as c:
        r = _post(c, recon_scene, glb, meshes="true")
        assert r.status_code == 422 and "reconstruction" in r.json()["detail"]
