"""runtime.meshing: the unit box frame, marching cubes on occupancy grids, placing meshes;
and that it runs without torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.meshing import (
    decode_grid,
    mesh_from_logits,
    place_mesh,
    unit_grid,
    unit_to_world,
    world_to_unit,
)

ROOT = Path(__file__).resolve().parents[2]


def _sphere_logits(resolution: int, radius: float) -> np.ndarray:
    g = unit_grid(resolution)
    return (radius - np.linalg.norm(g, axis=1)).reshape((resolution,) * 3)


def test_world_and_unit_frames_round_trip_and_map_the_box_to_the_unit_cube():
    box = np.array([1.0, -2.0, 0.5, 0.4, 1.2, 0.9, 0.7])
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    np.testing.assert_allclose(unit_to_world(world_to_unit(pts, box), box), pts, atol=1e-12)
    corners = np.array([[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5)
                        for sz in (-0.5, 0.5)])
    from runtime.boxes import box_corners

    world = unit_to_world(corners, box)
    ref = box_corners(box[None])[0]
    d = np.linalg.norm(world[:, None] - ref[None], axis=2).min(axis=1)
    np.testing.assert_allclose(d, 0.0, atol=1e-9)  # every unit corner is a box corner


def test_marching_cubes_of_a_sphere_lies_on_the_sphere():
    verts, faces = mesh_from_logits(_sphere_logits(32, 0.35))
    assert len(faces) > 100 and faces.dtype == np.int64
    r = np.linalg.norm(verts, axis=1)
    np.testing.assert_allclose(r, 0.35, atol=0.01)  # within a third of a cell (1.1 / 32)
    import trimesh

    mesh = trimesh.Trimesh(verts, faces)
    assert mesh.volume > 0  # outward-facing
    np.testing.assert_allclose(mesh.volume, 4 / 3 * np.pi * 0.35**3, rtol=0.05)


def test_marching_cubes_closes_a_solid_touching_the_grid_border():
    full = np.ones((8, 8, 8), np.float32)
    verts, faces = mesh_from_logits(full - 2.0)
    assert len(faces) == 0 and verts.shape == (0, 3)  # all outside: no surface
    verts, faces = mesh_from_logits(full)  # all inside: the padding closes it
    assert len(faces) == 0  # nothing crosses inside the grid itself
    half = np.full((8, 8, 8), -1.0, np.float32)
    half[:, :, :4] = 1.0  # the lower half of the grid is solid, touching 5 of its faces
    verts, faces = mesh_from_logits(half)
    import trimesh

    assert trimesh.Trimesh(verts, faces).is_watertight


def test_mesh_from_logits_rejects_a_non_cubic_grid():
    with pytest.raises(ValueError, match="cubic"):
        mesh_from_logits(np.zeros((4, 4, 5)))
    with pytest.raises(ValueError, match="NaN"):
        mesh_from_logits(np.full((4, 4, 4), np.nan))


def test_placed_mesh_spans_its_box():
    inside = np.abs(unit_grid(24)).max(axis=1) < 0.5  # the unit box itself
    verts, faces = mesh_from_logits(np.where(inside, 1.0, -1.0).reshape(24, 24, 24))
    box = np.array([2.0, 1.0, 0.45, 0.5, 1.5, 0.9, np.pi / 2])
    mesh = place_mesh(verts, faces, box)
    lo, hi = mesh.bounds
    # yaw = 90 degrees: the box's x extent lies along world y
    np.testing.assert_allclose(hi - lo, [1.5, 0.5, 0.9], atol=0.1)
    np.testing.assert_allclose((hi + lo) / 2, box[:3], atol=0.05)


def test_decode_grid_chunks_and_keeps_the_grid_order():
    calls = []

    def decoder(codes, points):
        calls.append(len(points))
        return codes[:, :1] + points[None, :, 0] * 0 + points[None, :, 2]

    codes = np.array([[0.0], [1.0]], np.float32)
    grids = decode_grid(decoder, codes, 6, chunk=40)
    assert len(calls) > 1 and sum(calls) == 6**3
    g = unit_grid(6).reshape(6, 6, 6, 3)
    np.testing.assert_allclose(grids[1], 1.0 + g[..., 2], atol=1e-6)


def test_meshing_runs_without_torch():
    code = (
        "import sys\n"
        "sys.modules['torch'] = None  # any import of torch fails\n"
        "import numpy as np\n"
        "from runtime.meshing import mesh_from_logits, place_mesh, unit_grid\n"
        "g = unit_grid(16)\n"
        "v, f = mesh_from_logits((0.3 - np.linalg.norm(g, axis=1)).reshape(16, 16, 16))\n"
        "m = place_mesh(v, f, np.array([0, 0, 0, 1, 1, 1, 0.0]))\n"
        "assert len(m.faces) > 0\n"
        "import sdk.recon_eval, runtime.pipeline, sdk.detector\n"
        "print('ok', 'torch' in sys.modules and sys.modules['torch'] is not None)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ok", "False"]
