"""How far a model sees: the voxel grid's reach around the world origin and the largest depth
it predicts, and the check that a camera's view stays inside it. The scene boundaries (the
SDK's ``Detector``, the service's form) refuse a camera that leaves the grid by name, before
its points would fail deep in the voxelisation."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ModelReach:
    """How far from the world origin the model can place points: ``coordinate_limit_m`` =
    the voxel grid's reach (``runtime.voxelize.COORD_LIMIT`` x voxel_size), and the largest
    depth it predicts, ``depth_max_m`` (the manifest's depth range)."""

    coordinate_limit_m: float
    depth_max_m: float

    @classmethod
    def of(cls, owner: Any) -> ModelReach | None:
        """The reach of a bundle, or of an object holding one as ``bundle`` (a Detector);
        None when there is no bundle to say."""
        from runtime.voxelize import COORD_LIMIT

        bundle = getattr(owner, "bundle", owner)
        glue = getattr(bundle, "glue", None)
        depth = (getattr(bundle, "manifest", None) or {}).get("depth") or {}
        if glue is None or not isinstance(depth, Mapping) or "max" not in depth:
            return None
        return cls(COORD_LIMIT * float(glue.voxel_size), float(depth["max"]))

    def frustum_extent(self, K: Any, size: tuple[int, int], translation: Any) -> float:
        """How far from the world origin (metres) a camera of intrinsics ``K`` (3, 3) pixels,
        image ``size`` = (width, height) and centre ``translation`` (3,) world frame sees, out
        to ``depth_max_m`` at most: |centre| + depth_max x a bound of the widest ray."""
        w, h = size
        fx, s, cx, fy, cy = (float(K[i][j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2)))
        # the ray through pixel (u, v) is (x, y, 1) with y = (v - cy) / fy and
        # x = (u - cx - s y) / fx; over the image |y| <= dy and |x| <= dx (inf on overflow)
        dy = max(abs(cy), abs(h - cy)) / fy
        dx = (max(abs(cx), abs(w - cx)) + abs(s) * dy) / fx
        ray = math.hypot(dx, dy, 1.0)
        return math.hypot(*(float(v) for v in translation)) + self.depth_max_m * ray

    def problem(self, K: Any, size: tuple[int, int], pose: Any) -> str | None:
        """Why a camera (K (3, 3) pixels of an image of ``size``, ``pose`` (4, 4)
        camera-to-world) sees beyond the grid, or None when its view stays inside."""
        far = self.frustum_extent(K, size, [pose[i][3] for i in range(3)])
        if far <= self.coordinate_limit_m:
            return None
        return (f"this camera sees points up to {far:.4g} m from the world origin, beyond the "
                f"{self.coordinate_limit_m:.4g} m the model's voxel grid reaches (check the "
                "pose translation and the focal lengths of K)")
