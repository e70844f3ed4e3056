"""One training set from several generated ones: the train scenes of each (linked, not
copied), renamed where asked so that their scene ids stay unique, and the val split of the
first. For stage 3 on more than one look (docs/MODEL.md, "Stage 3 on broad scenes").

    .venv/bin/python studies/mix_datasets.py data/mix data/synth data/broad5=broad_

``DIR=PREFIX`` renames that set's scenes ``synth_N`` -> ``PREFIX N`` (the folder gets links
to the scene's files and its own ``annotation.json`` with the new ``scene_id``); a set
without a prefix is linked scene by scene as it is.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("sets", nargs="+", help="DIR or DIR=PREFIX; the first gives val")
    args = ap.parse_args()
    train = args.out / "train"
    train.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    for k, spec in enumerate(args.sets):
        folder, _, prefix = spec.partition("=")
        src = Path(folder).resolve()
        if k == 0 and not (args.out / "val").exists():
            os.symlink(src / "val", args.out / "val")
        for scene in sorted(p for p in (src / "train").iterdir() if p.is_dir()):
            name = scene.name.replace("synth_", prefix) if prefix else scene.name
            if name in names:
                raise SystemExit(f"{scene}: scene id {name} is taken; give {folder} a prefix")
            dst = train / name
            names.append(name)
            if not prefix:
                if not dst.exists():
                    os.symlink(scene, dst)
                continue
            dst.mkdir(exist_ok=True)
            for item in scene.iterdir():
                if item.name == "annotation.json":
                    annotation = json.loads(item.read_text())
                    annotation["scene_id"] = name
                    (dst / item.name).write_text(json.dumps(annotation))
                elif not (dst / item.name).exists():
                    os.symlink(item, dst / item.name)
    val = sorted(p.name for p in (args.out / "val").iterdir()) if (args.out / "val").exists() \
        else []
    (args.out / "splits.json").write_text(json.dumps({"train": names, "val": val}, indent=1))
    print(f"{args.out}: {len(names)} train scenes, {len(val)} val")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
