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


def _budget(run: Path) -> dict:
    """What one row trained on: detection steps, scenes, cached draws, wall minutes."""
    out: dict = {}
    cfg_path = run / "config.json"
    if cfg_path.exists():
        cfg = json.loads(cfg_path.read_text())
        out["detect_steps"] = {s["name"]: s["steps"] for s in cfg["stages"]}.get("detect")
        out["cache_draws"] = cfg.get("cache_draws")
        train = Path(cfg["data"]) / "train"
        if train.is_dir():
            out["train_scenes"] = sum(1 for p in train.iterdir() if p.is_dir())
    log = run / "log.jsonl"
    if log.exists():
        lines = log.read_text().splitlines()
        if lines:
            out["detect_minutes"] = round(json.loads(lines[-1])["seconds"] / 60.0, 1)
    return out


def collect(root: Path) -> dict:
    rows: dict[str, dict] = {}
    budgets: dict[str, dict] = {}
    for variant, *_ in ROWS:
        path = root / variant / "eval" / "metrics.json"
        if path.exists():
            rows[variant] = json.loads(path.read_text())
            budgets[variant] = _budget(root / variant)
    oracle = root / "ps-oracle" / "eval" / "metrics.json"
    if oracle.exists():
        rows["ps-oracle-depth"] = json.loads(oracle.read_text())
        budgets["ps-oracle-depth"] = _budget(root / "ps-oracle")
    # one step count for every row, or None when the rows trained for different counts (an
    # equal-time budget): the table then gives each row's steps
    counts = {b.get("detect_steps") for b in budgets.values()}
    steps = counts.pop() if len(counts) == 1 else None
    return {"detect_steps": steps, "budgets": budgets, "rows": rows}


def _cells(record: dict, budget: dict, with_steps: bool) -> str:
    m = record["metrics"]
    chair, mean = m["classes"]["chair"], m["mean"]
    steps = f" | {budget.get('detect_steps', '—')}" if with_steps else ""
    return (f"{chair['ap@0.5']:.3f} | {chair['ap@0.25']:.3f} | {mean['ap@0.25']:.3f} | "
            f"{mean['ap@0.5']:.3f} | {budget.get('detect_minutes', '—')}{steps}")


def to_markdown(table: dict) -> str:
    mixed = table.get("detect_steps") is None
    lines = [
        "| point sampling | multi-view feature | surface filter | paper chair AP@0.5 "
        "| chair AP@0.5 | chair AP@0.25 | mAP@0.25 | mAP@0.5 | detect-stage minutes |"
        + (" detection steps |" if mixed else ""),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if mixed else ""),
    ]
    rows, budgets = table["rows"], table.get("budgets", {})
    for variant, sampling, mv, sf, paper in ROWS:
        cells = (_cells(rows[variant], budgets.get(variant, {}), mixed) if variant in rows
                 else "not run | | | |" + (" |" if mixed else ""))
        lines.append(f"| {sampling} | {_mark(mv)} | {_mark(sf)} | {paper:.2f} | {cells} |")
    if "ps-oracle-depth" in rows:
        cells = _cells(rows["ps-oracle-depth"], budgets.get("ps-oracle-depth", {}), mixed)
        lines.append(f"| PS, oracle depth | yes | yes | — | {cells} |")
    first = next(iter(rows.values()))
    b = next(iter(budgets.values()), {})
    steps = ("the detection steps of its row" if mixed
             else f"{b.get('detect_steps')} detection steps")
    lines += ["", f"Budget per row: {steps} on {b.get('train_scenes', '?')} training scenes "
              f"({b.get('cache_draws')} cached draws each); evaluated on {first['scenes']} val "
              f"scenes, {first['frames']} keyframes, ground-truth 2D boxes."]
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
