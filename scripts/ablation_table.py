"""Collect the ablation runs of scripts/ablation.sh into docs/ablation.{json,md}.

    python scripts/ablation_table.py RUNS_ROOT [--out docs]

Reads RUNS_ROOT/<variant>/eval/metrics.json (written by `scatterdet eval --out`); the
oracle-depth row is the variant ps-oracle (trained and evaluated on rendered depth).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# (variant, point sampling, multi-view feature, surface filter, paper's chair AP@0.5 (Table 3))
ROWS = (
    ("gs", "GS", True, False, 0.33),
    ("ps-nomv", "PS", False, False, 0.34),
    ("ps-nosf", "PS", True, False, 0.56),
    ("ps", "PS", True, True, 0.57),
)


def _mark(flag: bool) -> str:
    return "yes" if flag else "no"


def collect(root: Path) -> dict:
    rows: dict[str, dict] = {}
    steps = None
    for variant, *_ in ROWS:
        path = root / variant / "eval" / "metrics.json"
        if path.exists():
            rows[variant] = json.loads(path.read_text())
            cfg = root / variant / "config.json"
            if cfg.exists():
                stages = json.loads(cfg.read_text())["stages"]
                steps = {s["name"]: s["steps"] for s in stages}.get("detect", steps)
    oracle = root / "ps-oracle" / "eval" / "metrics.json"
    if oracle.exists():
        rows["ps-oracle-depth"] = json.loads(oracle.read_text())
    return {"detect_steps": steps, "rows": rows}


def _cells(record: dict) -> str:
    m = record["metrics"]
    chair, mean = m["classes"]["chair"], m["mean"]
    return (f"{chair['ap@0.5']:.3f} | {chair['ap@0.25']:.3f} | {mean['ap@0.25']:.3f} | "
            f"{mean['ap@0.5']:.3f}")


def to_markdown(table: dict) -> str:
    lines = [
        "| point sampling | multi-view feature | surface filter | paper chair AP@0.5 "
        "| chair AP@0.5 | chair AP@0.25 | mAP@0.25 | mAP@0.5 |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    rows = table["rows"]
    for variant, sampling, mv, sf, paper in ROWS:
        cells = _cells(rows[variant]) if variant in rows else "not run | | |"
        lines.append(f"| {sampling} | {_mark(mv)} | {_mark(sf)} | {paper:.2f} | {cells} |")
    if "ps-oracle-depth" in rows:
        lines.append(f"| PS, oracle depth | yes | yes | — | {_cells(rows['ps-oracle-depth'])} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--out", type=Path, default=Path("docs"))
    args = ap.parse_args()
    table = collect(args.root)
    if not table["rows"]:
        raise SystemExit(f"{args.root}: no <variant>/eval/metrics.json found")
    md = to_markdown(table)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ablation.json").write_text(json.dumps(table, indent=2) + "\n")
    (args.out / "ablation.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
