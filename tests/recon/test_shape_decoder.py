"""The shape library's occupancy labels and the decoder's round trip: a training shape's code
(fitted back from its samples, decoder frozen) decodes to a mesh close to the shape."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from synth.shapes import MeshBuilder  # noqa: E402
from train.shape_library import build_library, union_occupancy  # noqa: E402


def test_union_occupancy_of_overlapping_convex_parts_is_exact():
    b = MeshBuilder()
    b.box((1.0, 0.2, 0.2), (0.0, 0.0, 0.0), 0)
    b.box((0.2, 1.0, 0.2), (0.0, 0.0, 0.0), 0)  # a cross: the two boxes overlap
    rot = np.array([[np.cos(0.5), -np.sin(0.5), 0], [np.sin(0.5), np.cos(0.5), 0], [0, 0, 1]])
    b.cylinder(0.1, 0.3, (0.0, 0.0, 0.5), 0, rot=rot, sections=64)
    v, f, _ = b.arrays()
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.6, 0.7, size=(20000, 3))
    occ, skipped = union_occupancy(v, f, pts)
    x, y, z = pts.T
    in_a = (abs(x) <= 0.5) & (abs(y) <= 0.1) & (abs(z) <= 0.1)
    in_b = (abs(x) <= 0.1) & (abs(y) <= 0.5) & (abs(z) <= 0.1)
    r = np.hypot(x, y)
    in_c = (abs(z - 0.5) <= 0.15) & (r <= 0.1 * np.cos(np.pi / 64))  # inscribed radius
    sure_out_c = r > 0.1
    assert skipped == 0
    assert np.array_equal(occ & ~(in_c ^ sure_out_c), (in_a | in_b | in_c) & ~(in_c ^ sure_out_c))


@pytest.fixture(scope="module")
def library(recon_scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    recon_scene.write(root / "train" / "synth_000000", "synth_000000")
    return build_library(root, "train", root / "library.npz", workers=1, progress=False)


def test_library_holds_every_object_in_the_unit_frame(library, recon_scene):
    assert len(library) == len(recon_scene.objects)
    np.testing.assert_allclose(np.abs(library.surface).max(axis=(0, 1)), 0.5, atol=1e-4)
    frac = library.occupancy.mean(axis=1)
    assert (frac > 0.05).all() and (frac < 0.95).all()


def test_decoder_round_trip_reproduces_a_training_shape(library):
    from runtime.meshing import unit_to_world
    from train.shape_fit import (
        decode_meshes,
        decoder_config,
        fit_codes,
        shape_scores,
        train_decoder,
    )

    torch.set_num_threads(1)
    cfg = decoder_config(code_dim=16, hidden=64, layers=2, frequencies=4, grid=32)
    decoder, codes = train_decoder(library, cfg, steps=400, batch_shapes=len(library),
                                   points=512, lr=3e-3, progress=False)
    chairs = np.flatnonzero(library.labels == 0)
    assert len(chairs)
    one = library.subset(chairs[:1])
    fitted = fit_codes(decoder, one, steps=150, points=1024, progress=False)  # encode
    gt = np.stack([unit_to_world(s, b) for s, b in zip(one.surface, one.boxes)])
    for code in (codes[chairs[:1]], fitted):  # the code training gave it, and the fitted one
        meshes = decode_meshes(decoder, code, 32)  # decode, mesh
        cd, fs = shape_scores(meshes, one.boxes, gt)
        assert len(meshes[0][1]) > 0
        assert cd[0] < 0.003 and fs[0] > 90.0, (cd, fs)  # m^2; %, d = 0.004 m^2
