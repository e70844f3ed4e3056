"""Property tests of the bundle loader: ``load_bundle`` and ``create_sessions`` on random damage
to a small valid bundle (``tiny_bundle_writer``'s four tiny graphs and the no-box pair, with
the manifest sections the runtime reads), built once.

Each example edits the manifest (a value anywhere in it replaced by another of any JSON type,
a traversal path, a malformed checksum, NaN, a 400-digit number or deep nesting; a key removed
or added, optional stages included; ``config_sha256`` recomputed or not after a change to
``model_config``), or damages its text (truncated, overwritten, not UTF-8), and may damage a
stage graph (garbage, truncated, inputs renamed, another config's), with its checksum made to
match or not. What must hold:

- loading raises BundleError naming the manifest or the stage file, and a key on the path of
  what was changed; or gives a Bundle whose every property the runtime reads works, with the
  glue parameters of their declared types;
- building its sessions raises BundleError naming the stage's file, or gives sessions that
  run every stage on arrays made to the manifest's specs;
- no other exception, and nothing written into the bundle.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import typing
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from runtime.bundle import (
    MANIFEST_NAME,
    OPTIONAL_STAGES,
    Bundle,
    BundleError,
    config_sha256,
    create_sessions,
    file_sha256,
    load_bundle,
    run_stage,
)
from runtime.glue import GlueParams

PROPERTY = settings(settings.get_profile("property"))  # tests/conftest.py

NO_BOX = ("backbone_no_box", "proposal_no_box")
RENAMED = (("x", "points"), ("idx", "x"), ("a", "b"))  # the tiny graph's inputs: x, idx
GLUE_TYPES = typing.get_type_hints(GlueParams)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory, tiny_bundle_writer, tiny_graph) -> dict[str, Any]:
    """The valid bundle: its folder (never changed), manifest and stage files, and the graphs
    a damaged stage may get instead (inputs renamed, another model config)."""
    root = tiny_bundle_writer(tmp_path_factory.mktemp("pristine"))
    manifest = json.loads((root / MANIFEST_NAME).read_text())
    for name in NO_BOX:  # the no-box pair: copies of the stages they stand in for
        shutil.copy(root / "backbone.onnx", root / f"{name}.onnx")
        manifest["stages"][name] = {**manifest["stages"]["backbone"], "file": f"{name}.onnx"}
    manifest["model"] = {"name": "tiny", "version": "1"}
    manifest["inference"] = {"keyframes": 8, "mesh_grid": 8,
                             "session": {"cpu_mem_arena": True, "arena_shrinkage": False}}
    manifest["decode"] = {"default_score_threshold": 0.5,
                          "default_score_threshold_no_boxes": 0.4}
    (root / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1))
    bundle = load_bundle(root)
    _check_usable(bundle)
    graphs = {s.file: (root / s.file).read_bytes() for s in bundle.stages.values()}
    others = tmp_path_factory.mktemp("other_graphs")
    swaps = {names: tiny_graph(others / f"{'_'.join(names)}.onnx", manifest["config_sha256"],
                               names).read_bytes() for names in RENAMED}
    swaps["other_config"] = tiny_graph(others / "other.onnx", "0" * 64).read_bytes()
    return {"root": root, "manifest": manifest, "graphs": graphs, "swaps": swaps}


@pytest.fixture(scope="module")
def bundle_dir(pristine, tmp_path_factory) -> Path:
    """The folder each example damages: hard links to the pristine stage files (a damaged one
    is a new file in its place) and a manifest written per example."""
    root = tmp_path_factory.mktemp("bundle")
    for name in pristine["graphs"]:
        os.link(pristine["root"] / name, root / name)
    return root


# --------------------------------------------------------------------------------------------
# Damage


@dataclass(frozen=True)
class Edit:
    """``op`` (replace, delete, add) at ``path`` (keys and indices into the manifest) with
    ``value`` (for add: ``(key, value)``)."""

    op: str
    path: tuple[Any, ...]
    value: Any = None


STAGE_FILES = st.sampled_from([
    "../backbone.onnx", "/etc/passwd", "sub/backbone.onnx", "..", ".", "", "backbone.onnx/",
    "..\\backbone.onnx", "backbone\0.onnx", "proposal.onnx", "missing.onnx", "é" * 300])
CHECKSUMS = st.sampled_from(["0" * 64, "g" * 64, "0" * 63, " " + "0" * 63, "", "A" * 64]) | (
    st.text(alphabet="0123456789abcdefABCDEFxyz :", min_size=60, max_size=68))
SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 10**400, -1, 0, 1, 0.5, 2**63, True,
                           False, None, "", "float32", "int64", "int32", [], {}, [[[[]]]],
                           "scatterdet-bundle/1", "scatterdet-bundle/2"])
JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=3)
                    | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)
VALUES = SPECIAL | JSON | STAGE_FILES | CHECKSUMS
NEW_KEYS = st.sampled_from([*OPTIONAL_STAGES, "session", "keyframes", "mesh_grid", "refine",
                            "shape_grid", "x"]) | st.text(max_size=6)


@st.composite
def edits(draw, manifest: dict[str, Any]) -> Edit:
    path: list[Any] = []
    node: Any = manifest
    while isinstance(node, (dict, list)) and node and draw(st.integers(0, 4)) > 0:
        key = draw(st.sampled_from(sorted(node)) if isinstance(node, dict)
                   else st.integers(0, len(node) - 1))
        path.append(key)
        node = node[key]
    op = draw(st.sampled_from(["replace", "delete", "add"]))
    if op == "delete" and not path:
        op = "replace"
    if op == "add":
        if not isinstance(node, dict):
            op = "replace"
        else:
            return Edit(op, tuple(path), (draw(NEW_KEYS), draw(VALUES)))
    if path and path[-1] == "file":
        return Edit(op, tuple(path), draw(STAGE_FILES | VALUES))
    if path and path[-1] == "sha256":
        return Edit(op, tuple(path), draw(CHECKSUMS | VALUES))
    return Edit(op, tuple(path), draw(VALUES))


def _edit(out: dict[str, Any], edit: Edit) -> Any:
    """``out`` with ``edit`` made in place (an edit whose path an earlier edit took away
    changes nothing), or the value that replaces it all."""
    value = copy.deepcopy(edit.value)  # later edits may go into it: the drawn value stays
    if not edit.path and edit.op == "replace":
        return value
    node: Any = out
    for key in edit.path[:-1] if edit.op != "add" else edit.path:
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            return out
    if edit.op == "add":
        if isinstance(node, dict):
            node[value[0]] = value[1]
        return out
    last = edit.path[-1]
    try:
        if edit.op == "delete":
            del node[last]
        else:
            node[last] = value
    except (KeyError, IndexError, TypeError):
        pass
    return out


@st.composite
def text_damage(draw) -> tuple[str, Any]:
    kind = draw(st.sampled_from(["truncate", "overwrite", "latin1", "deep", "huge_int"]))
    if kind == "truncate":
        return kind, draw(st.floats(0, 1, exclude_max=True))
    if kind == "overwrite":
        return kind, (draw(st.floats(0, 1)), draw(st.binary(min_size=1, max_size=16)))
    return kind, draw(st.integers(2, 100_000)) if kind == "deep" else None


def _damaged_text(text: str, damage: tuple[str, Any]) -> bytes:
    kind, arg = damage
    data = text.encode("utf-8")
    if kind == "truncate":
        return data[: int(len(data) * arg)]
    if kind == "overwrite":
        at, junk = arg
        i = int(len(data) * at)
        return data[:i] + junk + data[i + len(junk):]
    if kind == "latin1":
        return text.replace('"tiny"', '"tiny\u00e9"').encode("latin-1")
    if kind == "deep":
        return ('{"format_version": ' + "[" * arg + "]" * arg + "}").encode()
    return text.replace('"version": "1"', '"version": ' + "9" * 5000).encode()


@st.composite
def graph_damage(draw, stages: list[str]) -> tuple[str, str, Any, bool]:
    """(stage, kind, argument, whether the manifest's checksum is made to match)."""
    stage = draw(st.sampled_from(stages))
    kind = draw(st.sampled_from(["garbage", "truncate", "renamed", "other_config", "empty"]))
    arg: Any = None
    if kind == "garbage":
        arg = draw(st.binary(max_size=64))
    elif kind == "truncate":
        arg = draw(st.floats(0, 1, exclude_max=True))
    elif kind == "renamed":
        arg = draw(st.sampled_from(RENAMED))
    return stage, kind, arg, draw(st.booleans())


# --------------------------------------------------------------------------------------------
# Checks


def _check_usable(b: Bundle) -> None:
    """Every property the runtime reads works, and the glue parameters have their types."""
    for name in ("format_version", "model_config", "config_sha256", "num_classes",
                 "model_name", "model_version", "keyframes", "default_score_threshold",
                 "default_score_threshold_no_boxes", "default_score_threshold_detector2d",
                 "session_settings", "has_reconstruction", "shape_grid", "mesh_grid",
                 "has_no_box_detector", "has_detector2d"):
        getattr(b, name)
    if b.has_detector2d:
        assert 0.0 <= b.detector2d_params.score_threshold <= 1.0
    for stage in b.stages:
        assert b.stage_path(stage).parent == b.root
    for f in fields(GlueParams):
        value, kind = getattr(b.glue, f.name), GLUE_TYPES[f.name]
        if kind in (bool, int, str):
            assert type(value) is kind, (f.name, value)
        elif kind is float:
            assert type(value) in (int, float) and math.isfinite(value), (f.name, value)
    assert all(isinstance(c, str) for c in b.classes) and b.classes
    w, h = b.glue.image_size
    assert type(w) is int and type(h) is int and w > 0 and h > 0


def _arrays(b: Bundle, stage: str) -> dict[str, np.ndarray]:
    """Inputs of a stage made to its manifest spec: 2 on every dynamic axis, zeros."""
    return {t.name: np.zeros([d if isinstance(d, int) else 2 for d in t.shape], t.dtype)
            for t in b.stages[stage].inputs}


def _names_a_key(message: str, edit: Edit) -> bool:
    if not edit.path:  # the whole manifest replaced
        return "manifest" in message
    keys = [str(k) for k in edit.path if isinstance(k, str)]
    if edit.op == "add":
        keys.append(str(edit.value[0]))
    if edit.path[:1] == ("format_version",):
        keys.append("format version")
    if edit.path[:1] == ("model_config",):  # hashed, and the glue section is derived from it
        keys += ["config_sha256", "glue", "model_config"]
    return any(k and (repr(k) in message or k in message or k.replace("_", " ") in message)
               for k in keys)


@PROPERTY
@given(data=st.data())
def test_load_bundle_on_damaged_manifests_and_graphs_raises_only_a_bundle_error(
        pristine, bundle_dir, data):
    base = pristine["manifest"]
    changes = data.draw(st.lists(edits(base), min_size=0, max_size=3), label="edits")
    manifest: Any = json.loads(json.dumps(base))  # a copy: the base stays as it is
    for edit in changes:
        manifest = _edit(manifest, edit) if isinstance(manifest, dict) else manifest
    rehash = data.draw(st.booleans(), label="rehash model_config")
    if rehash and isinstance(manifest, dict) and isinstance(manifest.get("model_config"), dict):
        try:
            manifest["config_sha256"] = config_sha256(manifest["model_config"])
        except ValueError:  # NaN in it: strict JSON has no words for it
            pass
    text = json.dumps(manifest)
    damage = data.draw(text_damage(), label="manifest text damage") if data.draw(
        st.integers(0, 5), label="text damage?") == 0 else None
    graph = data.draw(graph_damage(sorted(base["stages"])), label="graph damage") if data.draw(
        st.integers(0, 3), label="graph damage?") == 0 else None
    if not changes and damage is None and graph is None:
        graph = ("backbone", "garbage", b"", True)
    if graph is not None:
        text = _damage_graph(bundle_dir, pristine, graph, manifest, text)
    (bundle_dir / MANIFEST_NAME).unlink(missing_ok=True)
    (bundle_dir / MANIFEST_NAME).write_bytes(
        _damaged_text(text, damage) if damage else text.encode("utf-8"))
    before = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in bundle_dir.iterdir()}
    try:
        _load_and_run(bundle_dir, manifest, changes, damage, graph)
    finally:
        after = {p.name: (p.stat().st_size, p.stat().st_mtime_ns) for p in bundle_dir.iterdir()}
        _restore_graphs(bundle_dir, pristine)
    assert after == before, "loading wrote into the bundle"


def _load_and_run(root: Path, manifest: Any, changes: list[Edit], damage: Any,
                  graph: Any) -> None:
    try:
        b = load_bundle(root)
    except BundleError as exc:
        event(f"load: BundleError ({'text' if damage else 'edits'})")
        message = str(exc).replace(str(root), "<bundle>")
        assert "manifest.json" in message or any(
            f"file {name!r}" in message or f"for {name!r}" in message
            for name in _stage_files(root, manifest)), message
        if damage is None and changes and not (graph and not graph[3]):
            assert any(_names_a_key(message, e) for e in changes), (message, changes)
        return
    _check_usable(b)
    try:
        sessions = create_sessions(b, threads=1)
    except BundleError as exc:
        event("sessions: BundleError")
        message = str(exc)
        assert any(f"stage {s!r}: " in message and f"{spec.file!r}" in message
                   for s, spec in b.stages.items()), message
        return
    event("sessions built and run")
    for stage, session in sessions.items():
        out = run_stage(session, b.stages[stage], **_arrays(b, stage))
        assert set(out) == set(b.stages[stage].output_names)


def _stage_files(root: Path, manifest: Any) -> list[str]:
    """The stage files of the bundle folder, and the ones the manifest names."""
    stages = manifest.get("stages") if isinstance(manifest, dict) else None
    named = [spec["file"] for spec in stages.values()
             if isinstance(spec, dict) and isinstance(spec.get("file"), str)] if isinstance(
        stages, dict) else []
    return [p.name for p in root.iterdir() if p.suffix == ".onnx"] + named


def _damage_graph(root: Path, pristine: dict[str, Any], graph: tuple[str, str, Any, bool],
                  manifest: Any, text: str) -> str:
    """Replace a stage's file by a damaged one (a new file: the pristine one stays) and, when
    asked, make the manifest's checksum match it; returns the manifest text to write."""
    stage, kind, arg, match = graph
    path = root / f"{stage}.onnx"
    data = pristine["graphs"][path.name]
    path.unlink()
    if kind == "garbage":
        path.write_bytes(arg)
    elif kind == "truncate":
        path.write_bytes(data[: int(len(data) * arg)])
    elif kind == "empty":
        path.write_bytes(b"")
    else:  # inputs renamed, or exported with another model config
        path.write_bytes(pristine["swaps"][arg if kind == "renamed" else kind])
    spec = manifest.get("stages", {}) if isinstance(manifest, dict) else None
    if match and isinstance(spec, dict) and isinstance(spec.get(stage), dict):
        spec[stage]["sha256"] = file_sha256(path)
        return json.dumps(manifest)
    return text


def _restore_graphs(root: Path, pristine: dict[str, Any]) -> None:
    for name in pristine["graphs"]:
        path = root / name
        if path.stat().st_ino != (pristine["root"] / name).stat().st_ino:
            path.unlink()
            os.link(pristine["root"] / name, path)
