"""Mix two checkpoints of one model tensor by tensor: ``(1 - a) * base + a * tuned`` for every
floating-point tensor both hold with the same shape (BatchNorm statistics included); the
others are the tuned checkpoint's. Used to ask whether a fine-tune's gain survives halfway
back to the weights it started from (docs/MODEL.md, "Stage 3 on the detector's own boxes").
``--prefixes`` mixes only the tensors whose names start with one of them and keeps the base's
for the rest: with ``a`` 1 and ``model.backbone.``, the tuned run's backbone under the base's
every other part (the shipped checkpoint's recipe, docs/MODEL.md).

  .venv/bin/python studies/weight_mix.py BASE.safetensors TUNED.safetensors A OUT.safetensors \
      [--prefixes model.backbone.,...]
"""

from __future__ import annotations

import argparse

import numpy as np
from safetensors.numpy import load_file, save_file


def mix(base: dict[str, np.ndarray], tuned: dict[str, np.ndarray], a: float,
        prefixes: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    out = {}
    for name, t in tuned.items():
        b = base.get(name)
        if prefixes and not name.startswith(prefixes):
            if b is None:
                raise SystemExit(f"{name}: not in the base checkpoint, and not under {prefixes}")
            out[name] = b
        elif b is not None and b.dtype.kind == "f" and b.shape == t.shape:
            out[name] = ((1 - a) * b.astype(np.float64) + a * t.astype(np.float64)).astype(t.dtype)
        else:
            out[name] = t
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base")
    ap.add_argument("tuned")
    ap.add_argument("a", type=float, help="the tuned weights' share, 0..1")
    ap.add_argument("out")
    ap.add_argument("--prefixes", default="",
                    help="comma-separated name prefixes: mix only these, the base's elsewhere")
    args = ap.parse_args()
    if not 0.0 <= args.a <= 1.0:
        ap.error(f"a must lie in [0, 1], got {args.a}")
    base, tuned = load_file(args.base), load_file(args.tuned)
    prefixes = tuple(p for p in args.prefixes.split(",") if p)
    save_file(mix(base, tuned, args.a, prefixes), args.out,
              metadata={"format": "scatterdet-checkpoint/1"})
    differ = sum(name in base and not np.array_equal(base[name], t) for name, t in tuned.items())
    print(f"{args.out}: {len(tuned)} tensors, {differ} differ between the two")


if __name__ == "__main__":
    main()
