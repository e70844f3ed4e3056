"""Training the shape decoder auto-decoder style, fitting codes, and scoring reconstructions.

``train_decoder``: one learnable code per training object (initialised near 0) optimised
jointly with :class:`train.shape_decoder.ShapeDecoder` (DeepSDF's auto-decoder): binary
cross-entropy of the occupancy logits at the library's sample points plus a Gaussian prior on
the codes (``CODE_PRIOR * |code|^2``). The codes it ends with are the ground-truth codes of the
training objects (the paper computes them offline with its decoder too).

``fit_codes``: codes of new shapes with the decoder frozen (the same loss, codes only): held-out
shapes for the decoder's own reconstruction quality.

``reconstruction_metrics``: meshes decoded on the runtime's grid (``runtime.meshing``), placed
by a box, 2048 surface points against 2048 of the ground truth, Chamfer distance and F-score
(``runtime.metrics``, FORMAT.md), per class.

Run directory of ``scatterdet shape-decoder`` (``run_shape_decoder``)::

    config.json            the decoder's ModelConfig fields and the training settings
    decoder.safetensors    ``shape_decoder.*`` weights (the names inside ScatterDet)
    codes.npz              scene_ids, object_index, labels, codes (S, D): training objects
    library_train.npz      the shape libraries (train/shape_library.py)
    library_val.npz
    metrics.json           held-out (val) and training-object reconstruction quality
    metrics.md             the same as a table
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as Fn
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from runtime.meshing import (
    decode_grid,
    mesh_from_logits,
    place_mesh,
    sample_mesh_points,
    unit_to_world,
)
from runtime.metrics import chamfer_distance, f_score
from runtime.scene import CLASSES
from train.config import ModelConfig
from train.shape_decoder import ShapeDecoder
from train.shape_library import ShapeLibrary, build_library

CODE_PRIOR = 1e-4
"""Weight of |code|^2 (mean over dimensions) in the auto-decoder loss."""
F_SCORE_THRESHOLD = 0.004
"""The paper's F-score threshold d on the squared distance, m^2."""
EVAL_POINTS = 2048


def decoder_config(code_dim: int = 32, hidden: int = 128, layers: int = 4,
                   frequencies: int = 6, grid: int = 32) -> ModelConfig:
    """A ModelConfig carrying only the decoder's fields (the rest at their defaults)."""
    return ModelConfig(shape_code_dim=code_dim, shape_hidden=hidden, shape_layers=layers,
                       shape_frequencies=frequencies, shape_grid=grid)


def _lr(base: float, step: int, steps: int) -> float:
    warm = min(50, steps // 10)
    if step < warm:
        return base * (step + 1) / warm
    t = (step - warm) / max(steps - warm, 1)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t)))


def _batch(lib: ShapeLibrary, shapes: np.ndarray, points: int, rng: np.random.Generator
           ) -> tuple[torch.Tensor, torch.Tensor]:
    n = lib.occ_points.shape[1]
    pick = rng.integers(0, n, size=(len(shapes), points))  # (B, P)
    xyz = lib.occ_points[shapes[:, None], pick]  # (B, P, 3)
    occ = lib.occupancy[shapes[:, None], pick]  # (B, P)
    return torch.from_numpy(xyz), torch.from_numpy(occ.astype(np.float32))


def occupancy_loss(decoder: ShapeDecoder, codes: torch.Tensor, xyz: torch.Tensor,
                   occ: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """BCE of the decoder's logits (codes (B, D), xyz (B, P, 3)) against occ (B, P) in {0, 1},
    and the code prior; both scalars."""
    logits = decoder(codes, xyz)  # (B, P)
    bce = Fn.binary_cross_entropy_with_logits(logits, occ)
    prior = codes.pow(2).mean()
    return bce, prior


def train_decoder(lib: ShapeLibrary, cfg: ModelConfig, *, steps: int = 1000,
                  batch_shapes: int = 128, points: int = 160, lr: float = 2e-3, seed: int = 0,
                  progress: bool = True, log: list[dict] | None = None
                  ) -> tuple[ShapeDecoder, np.ndarray]:
    """Decoder and one code per object of ``lib`` (S, D) float32, trained jointly."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    decoder = ShapeDecoder(cfg)
    codes = torch.nn.Parameter(torch.randn(len(lib), cfg.shape_code_dim) * 0.01)
    opt = torch.optim.Adam([{"params": decoder.parameters()}, {"params": [codes]}], lr=lr)
    bar = tqdm(range(steps), desc="decoder", disable=not progress, dynamic_ncols=True)
    avg = 0.0
    t0 = time.perf_counter()
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = _lr(lr, step, steps)
        shapes = rng.choice(len(lib), size=min(batch_shapes, len(lib)), replace=False)
        xyz, occ = _batch(lib, shapes, points, rng)
        bce, prior = occupancy_loss(decoder, codes[torch.from_numpy(shapes)], xyz, occ)
        loss = bce + CODE_PRIOR * prior * cfg.shape_code_dim
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        b, c = float(bce.detach()), float(prior.detach())
        avg = b if step == 0 else 0.95 * avg + 0.05 * b
        bar.set_postfix(bce=f"{avg:.4f}", code=f"{c:.3g}")
        if log is not None and ((step + 1) % 50 == 0 or step + 1 == steps):
            log.append({"step": step + 1, "bce": round(avg, 5), "code_sq": c,
                        "seconds": round(time.perf_counter() - t0, 1)})
    return decoder.eval(), codes.detach().numpy().astype(np.float32)


def fit_codes(decoder: ShapeDecoder, lib: ShapeLibrary, *, steps: int = 300,
              points: int = 256, lr: float = 1e-2, seed: int = 0, progress: bool = True
              ) -> np.ndarray:
    """Codes (S, D) float32 of the shapes of ``lib`` with ``decoder`` frozen."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    dim = decoder.code_in.in_features
    codes = torch.nn.Parameter(torch.zeros(len(lib), dim))
    opt = torch.optim.Adam([codes], lr=lr)
    for p in decoder.parameters():
        p.requires_grad_(False)
    everything = np.arange(len(lib))
    try:
        for step in tqdm(range(steps), desc="fit codes", disable=not progress,
                         dynamic_ncols=True):
            for g in opt.param_groups:
                g["lr"] = _lr(lr, step, steps)
            xyz, occ = _batch(lib, everything, points, rng)
            bce, prior = occupancy_loss(decoder, codes, xyz, occ)
            loss = bce + CODE_PRIOR * prior * dim
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p in decoder.parameters():
            p.requires_grad_(True)
    return codes.detach().numpy().astype(np.float32)


def decoder_fn(decoder: ShapeDecoder):
    """The decoder as ``runtime.meshing.decode_grid`` wants it: numpy in, numpy out."""

    def run(codes: np.ndarray, points: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return decoder(torch.from_numpy(codes), torch.from_numpy(points)[None]).numpy()

    return run


def decode_meshes(decoder: ShapeDecoder, codes: np.ndarray, resolution: int
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Unit-frame (vertices, faces) of each code on the runtime's grid."""
    out = []
    for s in range(0, len(codes), 16):
        grids = decode_grid(decoder_fn(decoder), codes[s:s + 16], resolution)
        out.extend(mesh_from_logits(g) for g in grids)
    return out


def shape_scores(meshes: Sequence[tuple[np.ndarray, np.ndarray]], boxes: np.ndarray,
                 gt_points: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Chamfer (m^2) and F-score (%) of each unit-frame mesh placed by its box against its
    world-frame ground-truth points (S, M, 3); an empty mesh scores CD nan, F 0."""
    cd = np.full(len(meshes), np.nan)
    fs = np.zeros(len(meshes))
    for i, ((v, f), box, gt) in enumerate(zip(meshes, boxes, gt_points)):
        if len(f) == 0:
            continue
        try:
            pred = sample_mesh_points(place_mesh(v, f, box), EVAL_POINTS, seed=seed + i)
        except ValueError:
            continue
        cd[i] = chamfer_distance(pred, gt)
        fs[i] = f_score(pred, gt, F_SCORE_THRESHOLD)
    return cd, fs


def per_class_table(labels: np.ndarray, cd: np.ndarray, fs: np.ndarray) -> dict[str, Any]:
    """{class: {count, cd, f_score, empty}} and "all" (mean over objects); CD means leave out
    empty meshes (counted in ``empty``), F-score counts them as 0."""
    out: dict[str, Any] = {}
    for c, name in enumerate(CLASSES):
        sel = labels == c
        if not sel.any():
            continue
        ok = sel & np.isfinite(cd)
        out[name] = {"count": int(sel.sum()), "empty": int(sel.sum() - ok.sum()),
                     "cd": float(cd[ok].mean()) if ok.any() else None,
                     "f_score": float(fs[sel].mean())}
    ok = np.isfinite(cd)
    out["all"] = {"count": int(len(cd)), "empty": int((~ok).sum()),
                  "cd": float(cd[ok].mean()) if ok.any() else None,
                  "f_score": float(fs.mean()) if len(fs) else None}
    return out


def table_markdown(tables: dict[str, dict[str, Any]]) -> str:
    """Columns per table name: CD and F-score; one row per class."""
    names = list(tables)
    head = "| category | " + " | ".join(f"{n} CD | {n} F-score" for n in names) + " |"
    sep = "| --- |" + " --- | --- |" * len(names)
    rows = [head, sep]
    for cls in (*CLASSES, "all"):
        cells = []
        for n in names:
            r = tables[n].get(cls)
            if r is None:
                cells += ["-", "-"]
            else:
                cells += ["-" if r["cd"] is None else f"{r['cd']:.4f}", f"{r['f_score']:.2f}"]
        if any(c != "-" for c in cells):
            rows.append(f"| {cls} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def _subset_per_class(lib: ShapeLibrary, per_class: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    picks = []
    for c in range(len(CLASSES)):
        idx = np.flatnonzero(lib.labels == c)
        if len(idx):
            picks.append(np.sort(rng.choice(idx, size=min(per_class, len(idx)), replace=False)))
    return np.concatenate(picks)


def save_decoder(path: Path, decoder: ShapeDecoder) -> None:
    tensors = {f"shape_decoder.{k}": v.detach().cpu().contiguous()
               for k, v in decoder.state_dict().items()}
    save_file(tensors, str(path), metadata={"format": "scatterdet-shape-decoder/1"})


def load_decoder_weights(path: Path) -> dict[str, torch.Tensor]:
    """``shape_decoder.*`` tensors of a decoder.safetensors, with the prefix stripped."""
    tensors = load_file(str(path))
    return {k[len("shape_decoder."):]: v for k, v in tensors.items()
            if k.startswith("shape_decoder.")}


@dataclasses.dataclass(frozen=True)
class ShapeRun:
    """What ``scatterdet shape-decoder`` left in its run directory."""

    root: Path
    cfg: ModelConfig
    codes: np.ndarray  # (S, D) of library_train
    library: ShapeLibrary

    def decoder(self) -> ShapeDecoder:
        d = ShapeDecoder(self.cfg)
        d.load_state_dict(load_decoder_weights(self.root / "decoder.safetensors"))
        return d.eval()


def shape_fields(cfg: ModelConfig) -> dict[str, int]:
    """The ModelConfig fields of the reconstruction branch."""
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)
            if f.name.startswith("shape_")}


def load_shape_run(root: str | Path) -> ShapeRun:
    """Read a ``scatterdet shape-decoder`` run directory."""
    r = Path(root)
    for name in ("config.json", "decoder.safetensors", "codes.npz", "library_train.npz"):
        if not (r / name).is_file():
            raise ValueError(f"{r}: no {name} (is it a `scatterdet shape-decoder` run?)")
    rec = json.loads((r / "config.json").read_text())
    cfg = ModelConfig(**rec["model"])
    z = np.load(r / "codes.npz")
    lib = ShapeLibrary.load(r / "library_train.npz")
    if len(z["codes"]) != len(lib) or not np.array_equal(z["scene_ids"], lib.scene_ids):
        raise ValueError(f"{r}: codes.npz does not match library_train.npz")
    return ShapeRun(root=r, cfg=cfg, codes=z["codes"], library=lib)


def run_shape_decoder(data: Path, out: Path, *, steps: int = 1000, code_dim: int = 32,
                      hidden: int = 128, layers: int = 4, frequencies: int = 6, grid: int = 32,
                      eval_per_class: int = 20, fit_steps: int = 300, seed: int = 0,
                      threads: int = 0, progress: bool = True) -> dict[str, Any]:
    """Build the libraries, train the decoder and the training codes, score held-out (val)
    and training shapes; everything into ``out`` (see the module docstring)."""
    if threads:
        torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    cfg = decoder_config(code_dim, hidden, layers, frequencies, grid)
    train_lib = build_library(data, "train", out / "library_train.npz", seed=seed,
                              progress=progress)
    val_lib = build_library(data, "val", out / "library_val.npz", seed=seed + 1,
                            progress=progress)
    log: list[dict] = []
    t0 = time.perf_counter()
    decoder, codes = train_decoder(train_lib, cfg, steps=steps, seed=seed, progress=progress,
                                   log=log)
    train_seconds = time.perf_counter() - t0
    save_decoder(out / "decoder.safetensors", decoder)
    np.savez(out / "codes.npz", scene_ids=train_lib.scene_ids,
             object_index=train_lib.object_index, labels=train_lib.labels, codes=codes)
    settings = {"steps": steps, "seed": seed, "data": str(data), "train_shapes": len(train_lib),
                "val_shapes": len(val_lib), "train_seconds": round(train_seconds, 1),
                "code_prior": CODE_PRIOR}
    (out / "config.json").write_text(json.dumps({"model": shape_fields(cfg), **settings},
                                                indent=2))
    (out / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))

    tables: dict[str, dict[str, Any]] = {}
    held = val_lib.subset(_subset_per_class(val_lib, eval_per_class, seed))
    held_codes = fit_codes(decoder, held, steps=fit_steps, seed=seed, progress=progress)
    seen = _subset_per_class(train_lib, eval_per_class, seed)
    for name, lib, c in (("held-out (val, codes fitted)", held, held_codes),
                         ("training shapes (their codes)", train_lib.subset(seen), codes[seen])):
        meshes = decode_meshes(decoder, c, grid)
        gt = np.stack([unit_to_world(s, b) for s, b in zip(lib.surface[:, :EVAL_POINTS],
                                                          lib.boxes)])
        cd, fs = shape_scores(meshes, lib.boxes, gt, seed=seed)
        tables[name] = per_class_table(lib.labels, cd, fs)
    metrics = {"settings": {**settings, "grid": grid, "fit_steps": fit_steps,
                            "eval_per_class": eval_per_class, "f_score_threshold":
                            F_SCORE_THRESHOLD, "points": EVAL_POINTS,
                            "frame": "world, metres (mesh placed by the ground-truth box)"},
               "tables": tables}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "metrics.md").write_text(table_markdown(tables) + "\n")
    return metrics
