"""scripts/ablation_table.py: the Table 3 collector gives each row's detection steps when the
rows trained for different counts (an equal-time budget), and one count in the footer when
they did not."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("ablation_table",
                                                  ROOT / "scripts" / "ablation_table.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(root: Path, variant: str, steps: int, chair: float, mean: float, data: Path) -> None:
    run = root / variant
    (run / "eval").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({
        "stages": [{"name": "detect", "steps": steps}], "cache_draws": 3, "data": str(data)}))
    (run / "log.jsonl").write_text(json.dumps({"seconds": 600.0}) + "\n")
    cls = {"ap@0.25": chair, "ap@0.5": chair / 2}
    (run / "eval" / "metrics.json").write_text(json.dumps({
        "scenes": 60, "frames": 50,
        "metrics": {"classes": {"chair": cls}, "mean": {"ap@0.25": mean, "ap@0.5": mean / 2}}}))


def test_rows_of_different_step_counts_each_show_their_own(tmp_path):
    data = tmp_path / "data"
    for s in ("a", "b"):
        (data / "train" / s).mkdir(parents=True)
    mod = _module()
    _row(tmp_path / "eq", "gs", 500, 0.6, 0.5, data)
    _row(tmp_path / "eq", "ps", 1800, 0.8, 0.55, data)
    table = mod.collect(tmp_path / "eq")
    assert table["detect_steps"] is None
    md = mod.to_markdown(table)
    header, _, gs_line, _, _, ps_line = md.splitlines()[:6]
    assert header.endswith("detection steps |")
    assert gs_line.endswith("| 0.500 | 0.250 | 10.0 | 500 |")
    assert ps_line.endswith("| 0.550 | 0.275 | 10.0 | 1800 |")
    assert "the detection steps of its row on 2 training scenes" in md

    _row(tmp_path / "same", "gs", 500, 0.6, 0.5, data)
    _row(tmp_path / "same", "ps", 500, 0.8, 0.55, data)
    table = mod.collect(tmp_path / "same")
    assert table["detect_steps"] == 500
    md = mod.to_markdown(table)
    assert "detection steps |" not in md.splitlines()[0]
    assert "Budget per row: 500 detection steps on 2 training scenes" in md
