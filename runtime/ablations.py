"""The paper's ablation variants (Table 3) as overrides of the glue parameters, which are also
model config fields. Read by ``scatterdet train --ablation NAME`` and by the benchmark's
dense-grid rows; no imports, so that the CLI's light modules may import it."""

from __future__ import annotations

ABLATIONS: dict[str, dict[str, object]] = {
    "ps": {},  # the full method: scattered points, multi-view features, surface filter
    "ps-nosf": {"surface_filter": False},
    "ps-nomv": {"multiview": False, "surface_filter": False},
    # the paper's dense-grid baseline: every frame a grid point projects into (no occlusion test)
    "gs": {"point_sampling": "grid", "surface_filter": False, "visibility": 0.0,
           "voxel_size": 0.16, "num_proposals": 8192},
}
