"""Point normals two ways, on the points that `Detector.detect` really scatters: numpy's batched
``eigh`` of the einsum scatter matrices (what ``runtime.geometry.point_geometry`` did before) and
the closed form it uses now (``runtime.geometry.least_eigenvectors``). For every detect run (each
scene with and without its 2D boxes) it prints the points, the best-of-N time of each, the
largest difference of the two normals (up to sign) and the share of points whose neighbourhood
is ill-conditioned (the two least eigenvalues within ``EIGEN_GAP`` of the largest, where the
closed form hands the rows to ``eigh``).

    .venv/bin/python studies/normals_bench.py SCENE_DIR [SCENE_DIR ...] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import runtime.glue as glue
from runtime.geometry import EIGEN_GAP, least_eigenvectors, scatter_matrices
from sdk import Detector


def with_eigh(centred: np.ndarray) -> np.ndarray:
    cov = np.einsum("pki,pkj->pij", centred, centred)
    return np.linalg.eigh(cov)[1][:, :, 0]


def closed_form(centred: np.ndarray) -> np.ndarray:
    return least_eigenvectors(scatter_matrices(centred))


def _best(fn, centred: np.ndarray, repeats: int) -> tuple[float, np.ndarray]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(centred)
        best = min(best, time.perf_counter() - t)
    return best * 1e3, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    captured = []
    original = glue.point_geometry

    def spy(points, frame, poses, knn):  # type: ignore[no-untyped-def]
        captured.append((np.asarray(points, np.float64), np.asarray(knn)))
        return original(points, frame, poses, knn)

    glue.point_geometry = spy
    det = Detector()
    for scene in args.scenes:
        for boxes in (True, False):
            captured.clear()
            det.detect(scene, use_2d_boxes=boxes)
            pts, knn = captured[-1]
            nbr = pts[knn]
            centred = nbr - nbr.mean(axis=1, keepdims=True)
            t_eigh, a = _best(with_eigh, centred, args.repeats)
            t_closed, b = _best(closed_form, centred, args.repeats)
            diff = np.minimum(np.abs(a - b).max(1), np.abs(a + b).max(1)).max()
            lam = np.linalg.eigvalsh(np.einsum("pki,pkj->pij", centred, centred))
            gap = (lam[:, 1] - lam[:, 0]) / np.maximum(np.abs(lam).max(1), 1e-300)
            print(f"{scene} boxes={boxes}: {len(pts)} points, eigh {t_eigh:.1f} ms, closed "
                  f"form {t_closed:.1f} ms ({t_eigh / t_closed:.1f}x), max difference "
                  f"{diff:.1e}, ill-conditioned {100 * (gap < EIGEN_GAP).mean():.2f}%")


if __name__ == "__main__":
    main()
