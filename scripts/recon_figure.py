"""docs/img/recon.png: a val scene's ground-truth object meshes beside the reconstructed ones
(decoded from the predicted shape codes, placed by the predicted boxes), ray cast with Embree
(synth/_raycast.py) from two viewpoints and shaded by class colour. No OpenGL needed.

    python scripts/recon_figure.py --bundle models/scatterdet-synth \\
        --scene data/synth/val/synth_000300 --out docs/img/recon.png
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import trimesh

from runtime.boxes import box_iou_3d
from sdk.detector import Detector
from sdk.visualize import class_color, legend_strip, save_png, tile_grid
from synth._raycast import RayCaster

SIZE = (480, 360)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(3, 3) camera-to-world rotation, OpenCV axes (x right, y down, z forward)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def render(meshes: list[tuple[trimesh.Trimesh, int]], eye: np.ndarray, target: np.ndarray,
           lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the meshes (each with a class id) on a grey floor spanning the
    (3,) bounds lo..hi at height lo[2]."""
    w, h = SIZE
    parts, colors = [], []
    floor_z = float(lo[2])
    floor = trimesh.Trimesh([[lo[0], lo[1], floor_z], [hi[0], lo[1], floor_z],
                             [hi[0], hi[1], floor_z], [lo[0], hi[1], floor_z]],
                            [[0, 1, 2], [0, 2, 3]], process=False)
    for m, c in [*meshes, (floor, -1)]:
        parts.append(m)
        colors.append(np.tile((200, 200, 200) if c < 0 else class_color(c), (len(m.faces), 1)))
    scene = trimesh.util.concatenate(parts)
    face_rgb = np.concatenate(colors).astype(np.float64)
    f = 0.9 * w
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], axis=-1).reshape(-1, 3)
    R = _look_at(eye, target)
    dirs = rays @ R.T
    tri, _ = RayCaster(np.asarray(scene.vertices), np.asarray(scene.faces)).first_hit(
        np.repeat(eye[None], len(dirs), axis=0), dirs)
    img = np.full((h * w, 3), 255.0)
    hit = tri >= 0
    n = np.asarray(scene.face_normals)[tri[hit]]
    d = dirs[hit] / np.linalg.norm(dirs[hit], axis=1, keepdims=True)
    light = np.abs(np.einsum("ij,ij->i", n, d))  # two-sided headlight
    img[hit] = face_rgb[tri[hit]] * (0.35 + 0.65 * light[:, None])
    return np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)


def _title(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--bundle", default="models/scatterdet-synth")
    p.add_argument("--scene", default="data/synth/val/synth_000300")
    p.add_argument("--out", default="docs/img/recon.png")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--min-score", type=float, default=0.0,
                   help="draw reconstructions of detections scoring at least this")
    args = p.parse_args()

    from runtime.scene import read_scene

    scene = read_scene(args.scene)
    res = Detector(args.bundle).detect(scene, meshes=True, max_frames=args.frames)
    gt_boxes, gt_labels = scene.gt_boxes()
    gt = [(trimesh.load(scene.mesh_paths[o.id], process=False, force="mesh"), int(c))
          for o, c in zip(scene.objects or (), gt_labels) if o.id in scene.mesh_paths]
    # per ground-truth object, the reconstruction of its best-scoring detection among those
    # that found it (IoU > 0.25, the evaluation's rule), in the detection's predicted class
    iou = box_iou_3d(res.boxes, gt_boxes) if len(res.boxes) else np.zeros((0, len(gt_boxes)))
    best: dict[int, int] = {}
    for i in sorted(res.meshes or {}):
        if not iou.shape[1] or res.detections[i].score < args.min_score:
            continue
        j = int(iou[i].argmax())
        if iou[i, j] > 0.25 and (j not in best or res.detections[i].score
                                 > res.detections[best[j]].score):
            best[j] = i
    meshes = res.meshes or {}
    rec = [(meshes[i], res.detections[i].class_id) for i in best.values()]
    if not rec:
        raise SystemExit(f"{args.scene}: no reconstructed detection with IoU > 0.25")
    allv = np.concatenate([np.asarray(m.vertices) for m, _ in gt])
    center = (allv.min(axis=0) + allv.max(axis=0)) / 2
    span = float(np.ptp(allv[:, :2], axis=0).max())
    lo = allv.min(axis=0) - np.array([0.5, 0.5, 0.0])
    hi = allv.max(axis=0) + np.array([0.5, 0.5, 0.0])
    tiles = []
    for az in (0.8, 2.6):
        eye = center + np.array([np.cos(az) * span * 0.7, np.sin(az) * span * 0.7, span * 0.6])
        tiles.append(_title(render(gt, eye, center, lo, hi), "ground truth"))
        tiles.append(_title(render(rec, eye, center, lo, hi),
                            "reconstructed (predicted boxes + shape codes)"))
    grid = tile_grid(tiles, 2)
    out = np.concatenate([grid, legend_strip(grid.shape[1])])
    save_png(args.out, out)
    print(f"wrote {args.out}: {len(gt)} ground-truth objects, {len(rec)} of them found and "
          f"reconstructed (of {len(res.detections)} detections)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
