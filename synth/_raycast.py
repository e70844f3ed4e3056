"""Private: nearest-hit and occlusion ray queries against one triangle mesh.

The kernel is Embree through ``embreex`` (its public ``EmbreeScene`` / ``TriangleMesh``) when
that is installed (x86_64), called with raw float32 buffers; without it the same queries go
through trimesh's default intersector ``trimesh.Trimesh.ray`` (which is itself Embree-backed
when embreex is present, and a pure-numpy ray-triangle test otherwise). Both paths return the
same thing: the hit triangle and the ray parameter (Embree's float32 ``tfar``; the fallback
intersects the hit triangle's plane). ``tests/synth`` holds the two paths equal.
"""

from __future__ import annotations

import numpy as np
import trimesh

try:  # x86_64 wheels only
    from embreex import rtcore_scene as _rtcore_scene
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangleMesh
except ImportError:  # pragma: no cover - exercised on platforms without embreex wheels
    _rtcore_scene = None
    _EmbreeTriangleMesh = None

HAS_EMBREEX = _rtcore_scene is not None


def _as_rays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
        raise ValueError(f"origins and directions must both be (N, 3), got {o.shape} and {d.shape}")
    return o, d


class RayCaster:
    """Ray queries against a fixed triangle mesh.

    vertices: (V, 3) float64 world frame, metres; faces: (F, 3) integer indices.
    backend: "embreex" (default when installed) or "trimesh".
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str | None = None):
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"need vertices (V, 3) and faces (F>0, 3), got {v.shape}, {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError("faces index vertices out of range")
        if backend is None:
            backend = "embreex" if HAS_EMBREEX else "trimesh"
        if backend not in ("embreex", "trimesh"):
            raise ValueError(f"backend must be 'embreex' or 'trimesh', got {backend!r}")
        if backend == "embreex" and not HAS_EMBREEX:
            raise ValueError("backend 'embreex' requested but embreex is not installed")
        self.backend = backend
        self._v0 = v[f[:, 0]]  # (F, 3) a point on each triangle's plane
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), |n| = 2 area
        self._normals = n
        if backend == "embreex":
            # float32 world coordinates: ~1e-6 m resolution within the 10 m of a room.
            self._scene = _rtcore_scene.EmbreeScene()
            _EmbreeTriangleMesh(
                scene=self._scene, vertices=v.astype(np.float32), indices=f.astype(np.int32)
            )
        else:
            self._mesh = trimesh.Trimesh(v, f, process=False)

    def _plane_t(self, tri: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        n = self._normals[tri]
        denom = np.einsum("ij,ij->i", n, d)
        num = np.einsum("ij,ij->i", n, self._v0[tri] - o)
        with np.errstate(divide="ignore", invalid="ignore"):
            return num / denom

    def first_hit(
        self, origins: np.ndarray, directions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest triangle hit by each ray ``origins + t * directions``, t > 0.

        origins, directions: (N, 3) float world frame; directions need not be unit length.
        Returns tri (N,) int64 (-1 = no hit) and t (N,) float32 in units of |direction|
        (inf where nothing is hit).
        """
        if self.backend == "embreex":
            o = self._embree_origins(origins)
            d = np.ascontiguousarray(directions, dtype=np.float32)
            if d.shape != o.shape:
                raise ValueError(f"origins {o.shape} and directions {d.shape} differ in shape")
            if len(o) == 0:
                return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
            out = self._scene.run(o, d, output=1)
            tri = out["primID"].astype(np.int64)
            t = out["tfar"]
            t[tri < 0] = np.inf
            return tri, t
        o64, d64 = _as_rays(origins, directions)
        if len(o64) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
        tri = np.asarray(self._mesh.ray.intersects_first(o64, d64), dtype=np.int64)
        t = np.full(len(o64), np.inf, dtype=np.float32)
        hit = tri >= 0
        t[hit] = self._plane_t(tri[hit], o64[hit], d64[hit])
        return tri, t

    def _embree_origins(self, origins: np.ndarray) -> np.ndarray:
        o = np.asarray(origins)
        if o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"origins must be (N, 3), got {o.shape}")
        return np.ascontiguousarray(o, dtype=np.float32)

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Whether anything lies on each segment ``origins + t * directions``, 0 < t < 1.

        origins, directions: (N, 3) float world frame. Returns (N,) bool.
        """
        if self.backend == "embreex":
            o = self._embree_origins(origins)
            d = np.ascontiguousarray(directions, dtype=np.float32)
            if d.shape != o.shape:
                raise ValueError(f"origins {o.shape} and directions {d.shape} differ in shape")
            if len(o) == 0:
                return np.zeros(0, dtype=bool)
            far = np.full(len(o), 1.0 - 1e-4, dtype=np.float32)
            return np.asarray(self._scene.run(o, d, dists=far, query="OCCLUDED")) != -1
        tri, t = self.first_hit(origins, directions)
        return (tri >= 0) & (t < 1.0 - 1e-4)
