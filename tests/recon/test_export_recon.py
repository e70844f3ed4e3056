"""The reconstruction branch through export and the runtime: the proposal stage's shape codes
and the shape_decoder stage hold PyTorch within the parity tolerance (recorded in the
manifest), and the runtime's meshes come from the ONNX decoder."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from runtime.bundle import SHAPE_CODE, load_bundle  # noqa: E402


def test_manifest_lists_the_decoder_and_its_parity(recon_bundle, recon_model):
    bundle = load_bundle(recon_bundle)
    assert bundle.has_reconstruction
    assert list(bundle.stages) == ["image_encoder", "point_features", "backbone", "proposal",
                                   "shape_decoder"]
    assert bundle.stages["proposal"].output_names[-1] == SHAPE_CODE
    parity = bundle.manifest["parity"]["stages"]
    for stage in ("proposal", "shape_decoder"):
        assert parity[stage]["max_rel"] <= parity[stage]["rtol"] == 1e-4
        assert len(parity[stage]["cases"]) >= 2  # the example inputs at two sizes
    assert "shape_code" in parity["proposal"]["cases"][0]["outputs"]
    rec = bundle.manifest["reconstruction"]
    assert rec["code_dim"] == recon_model.cfg.shape_code_dim and rec["grid"] == 12


def test_head_export_parity_on_fresh_inputs(recon_bundle, recon_model):
    from export.onnx_export import ort_session, run_torch, stage_spec
    from export.wrappers import ProposalExport, ShapeDecoderExport, make_wrapper

    cfg = recon_model.cfg
    for stage, cls in (("proposal", ProposalExport), ("shape_decoder", ShapeDecoderExport)):
        feed = cls.dummy_inputs(cfg, scale=3, seed=7)
        spec = stage_spec(cfg, stage)
        ref = run_torch(make_wrapper(recon_model, stage), spec, feed)
        sess = ort_session(recon_bundle / f"{stage}.onnx")
        got = dict(zip(spec.output_names, sess.run(list(spec.output_names), feed)))
        for name, r in ref.items():
            scale = max(float(np.abs(r).max()), 1e-6)
            np.testing.assert_allclose(got[name], r, rtol=0, atol=1e-4 * scale)
    assert ref and "occupancy_logits" in ref


def test_runtime_meshes_are_the_torch_decoders_surface(recon_bundle, recon_model):
    from runtime.meshing import mesh_from_logits, unit_grid, world_to_unit
    from sdk.detector import Detector

    det = Detector(recon_bundle)
    rng = np.random.default_rng(0)
    codes = rng.normal(0, 0.3, size=(3, recon_model.cfg.shape_code_dim)).astype(np.float32)
    boxes = np.array([[0.0, 0.0, 0.5, 0.5, 0.6, 1.0, 0.3], [2.0, 1.0, 0.4, 1.5, 0.8, 0.8, -1.0],
                      [0.0, 3.0, 1.0, 0.4, 0.4, 2.0, 2.0]])
    meshes = det.pipeline.meshes(codes, boxes)
    g = 12
    with torch.inference_mode():
        logits = recon_model.shape_decoder(torch.from_numpy(codes),
                                           torch.from_numpy(unit_grid(g))[None]).numpy()
    for mesh, grid, box in zip(meshes, logits, boxes):
        verts, faces = mesh_from_logits(grid.reshape(g, g, g))
        if mesh is None:
            assert len(faces) == 0
            continue
        assert len(mesh.faces) == len(faces)
        np.testing.assert_allclose(world_to_unit(mesh.vertices, box), verts, atol=2e-3)
