"""train.shape_library.class_hulls: the refinement's class silhouettes from the shape library,
and the training config that puts them into the model config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from runtime.boxes import UNIT_CORNERS
from runtime.refine import RefineParams
from train.shape_library import ShapeLibrary, class_hulls, sphere_directions


def box_surface(lo, hi, n: int = 4000, seed: int = 0) -> np.ndarray:
    """(n, 3) points on the faces of the axis-aligned box [lo, hi] (unit frame)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = rng.uniform(lo, hi, size=(n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    pts[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return pts


def library_of(surfaces: list[np.ndarray], labels: list[int]) -> ShapeLibrary:
    s = len(surfaces)
    return ShapeLibrary(
        scene_ids=np.array([f"s{i}" for i in range(s)]), object_index=np.arange(s),
        object_ids=np.arange(s), labels=np.array(labels, dtype=np.int64),
        boxes=np.zeros((s, 7)), occ_points=np.zeros((s, 1, 3), np.float32),
        occupancy=np.zeros((s, 1), bool), surface=np.stack(surfaces).astype(np.float32))


CUBE = box_surface([-0.5] * 3, [0.5] * 3)
PANEL = box_surface([-0.5, -0.5, -0.5], [-0.3, 0.5, 0.5], seed=1)  # at the box's back


def test_sphere_directions_are_unit_and_spread():
    d = sphere_directions(48)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.abs(d.mean(axis=0)).max() < 0.05  # no side of the sphere favoured
    with pytest.raises(ValueError, match=">= 4"):
        sphere_directions(3)


def test_class_hulls_are_the_mean_silhouette_of_each_class():
    lib = library_of([CUBE, CUBE, PANEL, PANEL, CUBE], [0, 0, 1, 1, 3])
    hulls = np.array(class_hulls(lib, 4, points=48))
    assert hulls.shape == (4, 48, 3)
    # the cube's hull lies on the cube and reaches its faces
    assert np.abs(np.abs(hulls[0]).max(axis=1) - 0.5).max() < 0.02
    np.testing.assert_allclose(hulls[0].max(axis=0), 0.5, atol=0.02)
    # the panel's stays within the back fifth of the box
    assert hulls[1][:, 0].max() < -0.3 + 0.02 and hulls[1][:, 0].min() > -0.5 - 1e-6
    # a class with no object: its box's corners
    np.testing.assert_array_equal(np.unique(hulls[2], axis=0), np.unique(UNIT_CORNERS, axis=0))
    # and the hulls are what the refinement takes
    assert RefineParams.from_mapping({"hulls": hulls.tolist()}).hull_array().shape == (4, 48, 3)


def test_class_hulls_average_the_objects_extents():
    """The support of a Minkowski mean is the mean of the supports: a cube and a back panel
    of one class reach (0.5 + (-0.3)) / 2 = 0.1 towards the front."""
    hulls = np.array(class_hulls(library_of([CUBE, PANEL], [0, 0]), 1, points=48))
    assert abs(hulls[0][:, 0].max() - 0.1) < 0.02
    assert abs(hulls[0][:, 0].min() + 0.5) < 0.02


def test_training_config_puts_the_hulls_into_the_model_config(tmp_path):
    pytest.importorskip("torch")
    from runtime.glue import GlueParams
    from train.config import ModelConfig, TrainConfig
    from train.trainer import with_class_hulls

    library_of([CUBE, PANEL], [0, 1]).save(tmp_path / "library_train.npz")
    cfg = TrainConfig(shape_library=str(tmp_path), refine_hulls=24,
                      model=ModelConfig(refine={"rescore": 0.5}))
    model_cfg = with_class_hulls(cfg.model, cfg)
    assert model_cfg.refine["rescore"] == 0.5
    glue = GlueParams.from_config(model_cfg.to_dict())
    assert glue.refine.hull_array().shape == (len(model_cfg.classes), 24, 3)
    assert with_class_hulls(cfg.model, dataclasses.replace(cfg, refine_hulls=0)) is cfg.model
    with pytest.raises(ValueError, match="needs the multi-view refinement"):
        with_class_hulls(ModelConfig(refine=None), cfg)
    with pytest.raises(ValueError, match="needs shape_library"):
        with_class_hulls(cfg.model, dataclasses.replace(cfg, shape_library=""))
