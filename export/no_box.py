"""The no-box detector: a second backbone and proposal head for scattering whole images; and
the file format of every such stage-3 detector a bundle may carry beside its own (the
predicted-box detector, ``runtime.bundle.PREDICTED_BOX_STAGES``, is extracted, checked and
loaded the same way, from a stage-3 run on the 2D detector's boxes).

Without 2D boxes the points cover walls and floor and carry no class maps; one set of
stage-3 weights trained on both kinds of draws served the box mode worse the longer it
trained on the no-box draws (docs/HISTORY.md, "a longer no-box fine-tune"). So a bundle may carry a
second backbone and proposal stage, trained on whole-image draws only from the shipped
weights, which the runtime runs in place of the two when no 2D boxes are used
(``runtime.bundle.NO_BOX_STAGES``). The image and point stages are shared: the no-box weights
hold only the stage-3 tensors (``backbone.*``, ``proposal.*``), and a file of them is checked
against the base checkpoint it was trained from.

The weights are stored in float16, in their safetensors file and in the two ONNX graphs
(``export.onnx_export.store_weights_fp16``), and computed in float32: the eager model takes
the same rounded values (:func:`no_box_model`), so the stage parity holds as for the other
stages, and the committed model binaries stay under their size budget.

    .venv/bin/python -m export.no_box extract runs/nb1/model.safetensors \\
        --base models/scatterdet-synth-train/model.safetensors \\
        --out models/scatterdet-synth-train/no_box_detector.safetensors
    .venv/bin/python -m export.no_box merge \\
        models/scatterdet-synth-train/no_box_detector.safetensors \\
        --base models/scatterdet-synth-train/model.safetensors --out runs/nb_init.safetensors
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from train.model import ScatterDet

__all__ = ["STAGE3_PREFIXES", "extract_no_box_weights", "load_no_box_weights", "no_box_model"]

STAGE3_PREFIXES: tuple[str, ...] = ("backbone.", "proposal.")
"""The state-dict prefixes of what stage 3 trains (``train.trainer``: backbone and proposal);
the no-box detector's own tensors."""

FORMAT = "scatterdet-no-box-detector/1"
_KEY = "model."


def _is_stage3(name: str) -> bool:
    return name.startswith(STAGE3_PREFIXES)


def _stored(t: torch.Tensor) -> torch.Tensor:
    """A tensor as the no-box file stores it: floating point in float16, the rest as is."""
    t = t.detach().cpu().contiguous()
    return t.to(torch.float16) if t.is_floating_point() else t


def _stage3_of(tensors: Mapping[str, torch.Tensor], ref: Mapping[str, torch.Tensor],
              source: Path, ref_name: str) -> dict[str, torch.Tensor]:
    """The stage-3 tensors of ``tensors`` (unprefixed names), as the no-box file stores them,
    after checking them against ``ref``: every name in it with its shape, every stage-3 tensor
    present, and every other tensor equal to ``ref``'s (the shared image and point stages)."""
    out: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        if name not in ref or ref[name].shape != t.shape:
            raise ValueError(f"{source}: tensor {name!r} is not in {ref_name} with that shape "
                             "(a no-box detector has the base model's config)")
        if _is_stage3(name):
            out[name] = _stored(t)
        elif not torch.equal(t.to(ref[name].dtype), ref[name]):
            raise ValueError(f"{source}: {name!r} differs from {ref_name}: the no-box detector "
                             "shares the image and point stages, so only backbone.* and "
                             "proposal.* may differ")
    missing = [n for n in ref if _is_stage3(n) and n not in out]
    if missing:
        raise ValueError(f"{source}: stage-3 tensors missing: {missing[:5]}")
    return out


def extract_no_box_weights(checkpoint: str | Path, base: str | Path) -> dict[str, torch.Tensor]:
    """The stage-3 tensors of a run's checkpoint (``model.``-prefixed, float16), after checking
    that every other tensor equals ``base``'s: the run must have trained stage 3 only, from the
    base's frozen image and point stages, which the bundle shares."""
    own = _stage3_of(_read(Path(checkpoint)), _read(Path(base)), Path(checkpoint), str(base))
    return {_KEY + name: t for name, t in own.items()}


def save_no_box_weights(path: str | Path, tensors: Mapping[str, torch.Tensor],
                        base: str | Path) -> None:
    """Write the no-box tensors (from :func:`extract_no_box_weights`) as safetensors."""
    out = Path(path)
    tmp = out.with_suffix(".tmp")
    save_file(dict(tensors), str(tmp), metadata={"format": FORMAT, "base": Path(base).name})
    tmp.replace(out)


def load_no_box_weights(path: str | Path, model: ScatterDet) -> dict[str, torch.Tensor]:
    """The stage-3 tensors of a no-box weights file or of a full checkpoint (then rounded to
    float16 as the file would store them), without the ``model.`` prefix, checked against
    ``model``'s state dict: every stage-3 tensor present, with its shape, and nothing else
    unless it equals ``model``'s (a full checkpoint's shared stages)."""
    p = Path(path)
    return _stage3_of(_read(p), model.state_dict(), p, "the base model's state dict")


def no_box_model(model: ScatterDet, tensors: Mapping[str, torch.Tensor]) -> ScatterDet:
    """A copy of ``model`` (eval mode) with the no-box stage-3 tensors in place, each taken
    in the dtype of the model's own (float16 values widened exactly)."""
    nb = copy.deepcopy(model).eval()
    own = nb.state_dict()
    nb.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in tensors.items()}})
    return nb


def _read(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ValueError(f"{path}: no such weights file")
    try:
        tensors = load_file(str(path))
    except Exception as e:  # noqa: BLE001 - safetensors raises several kinds on a bad file
        raise ValueError(f"{path}: not a safetensors checkpoint ({e})") from None
    return {k[len(_KEY):]: v for k, v in tensors.items() if k.startswith(_KEY)}


def merge(weights: str | Path, base: str | Path, out: str | Path) -> None:
    """A full checkpoint: ``base`` with the no-box tensors in place (float32), e.g. the
    ``init`` of a run that continues training the no-box detector. ``weights`` is checked as
    :func:`load_no_box_weights` checks it."""
    ref = _read(Path(base))
    own = _stage3_of(_read(Path(weights)), ref, Path(weights), str(base))
    full = {_KEY + k: (own[k].to(v.dtype) if k in own else v).contiguous()
            for k, v in ref.items()}
    tmp = Path(out).with_suffix(".tmp")
    save_file(full, str(tmp), metadata={"format": "scatterdet-checkpoint/1"})
    tmp.replace(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m export.no_box",
                                 description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    e = sub.add_parser("extract", help="a run's stage-3 tensors as a float16 no-box file")
    e.add_argument("checkpoint", type=Path)
    m = sub.add_parser("merge", help="base checkpoint + no-box file -> full checkpoint")
    m.add_argument("weights", type=Path)
    for p in (e, m):
        p.add_argument("--base", type=Path, required=True, help="the shipped checkpoint")
        p.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.command == "extract":
        save_no_box_weights(args.out, extract_no_box_weights(args.checkpoint, args.base),
                            args.base)
    else:
        merge(args.weights, args.base, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
