"""The shape library of the reconstruction branch: every annotated object of a dataset split,
in the unit box frame (``runtime.meshing``), with occupancy samples to train the decoder on and
surface samples for the metrics.

Meshes and boxes come from the scene directories (``meshes/<id>.ply`` in the world frame and
``annotation.json``, FORMAT.md), which synth writes for every object, so nothing has to be
regenerated (synth is deterministic by seed: ``synth.generate.scene_layout(seed)`` rebuilds the
very same ``ShapeMesh`` objects, in their own frame, should a dataset lack its meshes).

Occupancy: synth builds every object as a union of closed convex primitives (boxes and tapered
cylinders, ``synth.shapes.MeshBuilder``), each stored as its own connected component; a point
is inside the object when it is inside any component (a half-space test against the
component's faces, in the unit frame: the affine map to it keeps convex solids convex). A
component that is not a closed convex solid falls back to ray-parity containment when it is
watertight, and is left out of the occupancy otherwise (counted in ``skipped_parts``).

Samples per object (unit frame): ``OCC_POINTS`` points, half near the surface (area-uniform
surface samples in metres, mapped to the unit frame, plus Gaussian offsets of ``NEAR_SIGMAS``)
and half uniform in ``[-0.55, 0.55]^3``, with their occupancy; ``SURFACE_POINTS`` area-uniform
surface samples (drawn in the world frame, so ``unit_to_world`` gives world samples back).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from runtime.meshing import sample_mesh_points, world_to_unit
from runtime.parallel import process_map
from runtime.scene import CLASSES

LIBRARY_VERSION = 1
OCC_POINTS = 4096
SURFACE_POINTS = 2048
NEAR_SIGMAS = (0.01, 0.04)
UNIFORM_EXTENT = 0.55


@dataclass(frozen=True, eq=False)
class ShapeLibrary:
    """S objects of one split.

    scene_ids: (S,) str; object_index: (S,) int64 position of the object in its scene's
    annotation (= its row in ``Scene.gt_boxes()``); object_ids: (S,) its annotation id;
    labels: (S,) int64 class ids; boxes: (S, 7) float64 world boxes;
    occ_points: (S, N, 3) float32 unit frame; occupancy: (S, N) bool;
    surface: (S, M, 3) float32 unit frame, area-uniform in the world.
    """

    scene_ids: np.ndarray
    object_index: np.ndarray
    object_ids: np.ndarray
    labels: np.ndarray
    boxes: np.ndarray
    occ_points: np.ndarray
    occupancy: np.ndarray
    surface: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, index: np.ndarray) -> ShapeLibrary:
        i = np.asarray(index)
        return ShapeLibrary(*(getattr(self, f)[i] for f in _FIELDS))

    def save(self, path: Path) -> None:
        np.savez(path, version=LIBRARY_VERSION, **{f: getattr(self, f) for f in _FIELDS})

    @classmethod
    def load(cls, path: Path) -> ShapeLibrary:
        z = np.load(path)
        if int(z["version"]) != LIBRARY_VERSION:
            raise ValueError(f"{path}: shape library version {int(z['version'])}, this code "
                             f"reads {LIBRARY_VERSION}")
        return cls(*(z[f] for f in _FIELDS))

    def index(self) -> dict[tuple[str, int], int]:
        """(scene id, object index) -> row."""
        return {(str(s), int(o)): i for i, (s, o) in enumerate(zip(self.scene_ids,
                                                                   self.object_index))}


_FIELDS = ("scene_ids", "object_index", "object_ids", "labels", "boxes", "occ_points",
           "occupancy", "surface")


# --------------------------------------------------------------------------------------------
# Occupancy of a union of convex parts


def mesh_parts(vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
    """Face indices of each connected component (faces sharing vertices) of a mesh."""
    n = len(vertices)
    adj = coo_matrix((np.ones(faces.size), (np.repeat(faces[:, 0], 3), faces.ravel())),
                     shape=(n, n))
    _, vlabel = connected_components(adj, directed=False)
    flabel = vlabel[faces[:, 0]]
    order = np.argsort(flabel, kind="stable")
    cuts = np.flatnonzero(np.diff(flabel[order])) + 1
    return np.split(order, cuts)


class _Part:
    """One component: half-spaces (normals (F, 3), offsets (F,)) when it is a convex solid,
    else a watertight trimesh for ray tests, else nothing."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.normals: np.ndarray | None = None
        self.offsets: np.ndarray | None = None
        self.mesh: trimesh.Trimesh | None = None
        tri = vertices[faces]  # (F, 3, 3)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(n, axis=1)
        keep = area > 1e-12
        used = np.unique(faces)
        if keep.sum() >= 4:
            n = n[keep] / area[keep, None]
            v0 = tri[keep, 0]
            centroid = vertices[used].mean(axis=0)
            flip = np.einsum("ij,ij->i", n, centroid - v0) > 0
            n[flip] *= -1
            d = np.einsum("ij,ij->i", n, v0)
            scale = float(np.ptp(vertices[used], axis=0).max())
            slack = (vertices[used] @ n.T - d).max()
            if slack <= 1e-6 * max(scale, 1e-9) and scale > 0:
                self.normals, self.offsets = n, d
                return
        m = trimesh.Trimesh(vertices, faces, process=True)
        if m.is_watertight and m.volume > 0:
            self.mesh = m

    @property
    def usable(self) -> bool:
        return self.normals is not None or self.mesh is not None

    def contains(self, points: np.ndarray) -> np.ndarray:
        if self.normals is not None and self.offsets is not None:
            return ((points @ self.normals.T - self.offsets) <= 0).all(axis=1)
        if self.mesh is not None:
            return np.asarray(self.mesh.contains(points), dtype=bool)
        return np.zeros(len(points), dtype=bool)


def union_occupancy(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
                    ) -> tuple[np.ndarray, int]:
    """(N,) bool: inside any part of the mesh; and the number of parts left out."""
    parts = [_Part(vertices, faces[idx]) for idx in mesh_parts(vertices, faces)]
    inside = np.zeros(len(points), dtype=bool)
    for p in parts:
        inside |= p.contains(points)
    return inside, sum(not p.usable for p in parts)


# --------------------------------------------------------------------------------------------
# Building


def _object_samples(mesh: trimesh.Trimesh, box: np.ndarray, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    seed = int(rng.integers(2**31))
    world_surface = sample_mesh_points(mesh, SURFACE_POINTS + OCC_POINTS // 2, seed=seed)
    unit_surface = world_to_unit(world_surface, box)  # (M + N/2, 3)
    surface = unit_surface[:SURFACE_POINTS]
    near = unit_surface[SURFACE_POINTS:]
    sig = np.repeat(np.asarray(NEAR_SIGMAS), int(np.ceil(len(near) / len(NEAR_SIGMAS))))
    near = near + rng.normal(size=near.shape) * sig[:len(near), None]
    uniform = rng.uniform(-UNIFORM_EXTENT, UNIFORM_EXTENT, size=(OCC_POINTS - len(near), 3))
    pts = np.concatenate([near, uniform])
    verts = world_to_unit(np.asarray(mesh.vertices), box)
    occ, skipped = union_occupancy(verts, np.asarray(mesh.faces, dtype=np.int64), pts)
    return pts.astype(np.float32), occ, surface.astype(np.float32), skipped


def _scene_shapes(args: tuple[str, int]) -> dict:
    scene_dir, seed = args
    root = Path(scene_dir)
    ann = json.loads((root / "annotation.json").read_text())
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in (*_FIELDS, "skipped")}
    for i, o in enumerate(ann.get("objects", [])):
        path = root / "meshes" / f"{o['id']}.ply"
        if not path.is_file():
            continue
        mesh = trimesh.load(path, process=False, force="mesh")
        box = np.array([*o["center"], *o["size"], o["yaw"]], dtype=np.float64)
        pts, occ, surface, skipped = _object_samples(mesh, box, rng)
        for k, v in (("scene_ids", ann.get("scene_id", root.name)), ("object_index", i),
                     ("object_ids", int(o["id"])), ("labels", CLASSES.index(o["label"])),
                     ("boxes", box), ("occ_points", pts), ("occupancy", occ),
                     ("surface", surface), ("skipped", skipped)):
            rows[k].append(v)
    return rows


def build_library(data: Path, split: str, out: Path, workers: int = 2, seed: int = 0,
                  limit: int | None = None, progress: bool = True) -> ShapeLibrary:
    """The shape library of ``data/<split>`` (every object that has a mesh), cached in ``out``
    (reused when present); deterministic by ``seed``."""
    if out.is_file():
        return ShapeLibrary.load(out)
    src = Path(data) / split
    scenes = sorted(p for p in src.iterdir() if (p / "annotation.json").is_file())
    if limit:
        scenes = scenes[:limit]
    if not scenes:
        raise ValueError(f"{src}: no scene with annotation.json")
    jobs = [(str(p), seed * 100003 + k) for k, p in enumerate(scenes)]
    rows: dict[str, list] = {k: [] for k in (*_FIELDS, "skipped")}
    for r in tqdm(process_map(_scene_shapes, jobs, workers), total=len(jobs),
                  desc=f"shapes {split}", unit="scene", disable=not progress):
        for k in rows:
            rows[k].extend(r[k])
    if not rows["labels"]:
        raise ValueError(f"{src}: no object has a mesh (meshes/<id>.ply)")
    lib = ShapeLibrary(
        scene_ids=np.array(rows["scene_ids"]), object_index=np.array(rows["object_index"]),
        object_ids=np.array(rows["object_ids"]), labels=np.array(rows["labels"]),
        boxes=np.stack(rows["boxes"]), occ_points=np.stack(rows["occ_points"]),
        occupancy=np.stack(rows["occupancy"]), surface=np.stack(rows["surface"]))
    skipped = int(np.sum(rows["skipped"]))
    if skipped:
        print(f"shape library {split}: {skipped} mesh parts were neither convex nor watertight "
              "and are left out of the occupancy")
    out.parent.mkdir(parents=True, exist_ok=True)
    lib.save(out)
    return lib


HULL_POINTS = 48
"""Points per class hull (the refinement fits T points per detection and frame: 48 are within
the measurement noise of 256 on val and train, 26 lose mAP@0.5)."""


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) float64 unit vectors spread evenly over the sphere (the Fibonacci lattice)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 4:
        raise ValueError(f"the number of directions must be an int >= 4, got {n!r}")
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    turn = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(turn) * np.sin(polar), np.sin(turn) * np.sin(polar),
                     np.cos(polar)], axis=1)


def class_hulls(library: ShapeLibrary, num_classes: int, points: int = HULL_POINTS
                ) -> list[list[list[float]]]:
    """Per class id, ``points`` unit-box-frame points of the Minkowski mean of the class's
    objects' convex hulls: the refinement's silhouettes (``runtime.refine.RefineParams.hulls``).

    The support point of a Minkowski sum in a direction is the sum of its terms' support
    points, so each point is, for one of ``points`` directions spread over the sphere, the
    mean over the class's objects of their surface sample farthest along it. The extent of the
    hull along any direction is then about the mean object's (a box's would be the largest
    object's corner), which is what a 2D box of the object's silhouette measures. A class
    with no object in the library gets its box's 8 corners (repeated to ``points``). Rounded to
    1e-4 for the JSON config.
    """
    from runtime.boxes import UNIT_CORNERS

    dirs = sphere_directions(points)
    out = []
    for c in range(num_classes):
        surf = library.surface[library.labels == c].astype(np.float64)  # (n, M, 3)
        if len(surf) == 0:
            hull = UNIT_CORNERS[np.arange(points) % len(UNIT_CORNERS)]
        else:
            far = (surf @ dirs.T).argmax(axis=1)  # (n, points): the farthest sample per dir
            hull = np.take_along_axis(surf, far[..., None], axis=1).mean(axis=0)
        out.append(np.round(hull, 4).tolist())
    return out
