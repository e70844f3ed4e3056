"""Property tests of the scene reader: ``runtime.scene.read_scene`` (which ``sdk.load_scene``
is) on random damage to one small valid scene (2 frames of 16x12 pixels, built once).

Each example writes the scene afresh, damages one to three of its files or folders (truncated
or garbage bytes, an image of another size, poses and intrinsics with NaN, inf, huge values or
the wrong shape, JSON that breaks the boxes2d or annotation contract, labels outside the
classes, boxes outside the image, deep nesting, missing files and folders, a folder, a pipe or
a symbolic link out of the scene in place of a file, extra files with unicode, very long or
id-like names), reads it and decodes every frame's colour and depth and the scene points.
What must hold (FORMAT.md):

- the read succeeds or raises SceneError whose message names a damaged file or folder (and
  the entry of a boxes2d list or of the annotation's objects when that entry was broken); no
  other exception, no hang (a watchdog alarm stops one), nothing written in the example's
  folder;
- a frame whose pose holds NaN or inf is skipped with a SceneWarning naming its pose file, and
  no other frame is skipped;
- a read that succeeds decodes every frame to the size its header gives, never keeps a frame
  whose files were made invalid, and, when every change left the contract's files as they
  were (ignored extra files, links to identical copies), gives exactly the undamaged scene.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from runtime.scene import (
    CLASSES,
    Box2D,
    Frame,
    Object3D,
    Scene,
    SceneError,
    SceneWarning,
    read_scene,
    write_scene,
)

PROPERTY = settings(settings.get_profile("property"))  # tests/conftest.py

HANG_SECONDS = 20.0
SIZE = (16, 12)  # (width, height) of the colour frames
K = np.array([[20.0, 0.0, 8.0], [0.0, 20.0, 6.0], [0.0, 0.0, 1.0]])
IDS = (0, 1)
COLOR = {0: "color/0.png", 1: "color/1.jpg"}
FILES = (COLOR[0], COLOR[1], "pose/0.txt", "pose/1.txt", "intrinsic/intrinsic_color.txt",
         "intrinsic/intrinsic_depth.txt", "depth/0.png", "boxes2d/0.json", "boxes2d/1.json",
         "annotation.json", "scene_points.ply")
FOLDERS = ("color", "pose", "intrinsic", "depth", "boxes2d")
MATRICES = ("pose/0.txt", "pose/1.txt", "intrinsic/intrinsic_color.txt",
            "intrinsic/intrinsic_depth.txt")
FRAME_EXTENSIONS = {"color": (".jpg", ".jpeg", ".png"), "pose": (".txt",), "depth": (".png",)}


def _pose(yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:3, :3] = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # OpenCV axes
    T[:3, 3] = t
    return T


def _write_base(root: Path) -> None:
    rng = np.random.default_rng(7)
    w, h = SIZE
    boxes = ((Box2D("chair", (1.0, 2.0, 9.0, 11.0), 0.9), Box2D("table", (4.0, 0.0, 16.0, 7.5))),
             (Box2D("sofa", (0.0, 0.0, 5.0, 5.0), 0.4), Box2D("bed", (3.0, 3.0, 15.0, 12.0))))
    frames = [Frame(frame_id=i, K=K, pose=_pose(0.4 * i, (1.0, 0.5 * i, 1.4)), image_size=SIZE,
                    image=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                    depth=(rng.uniform(0.5, 3.0, (6, 8)).astype(np.float32) if i == 0 else None),
                    depth_K=K / 2 + np.diag([0, 0, 0.5]), boxes2d=boxes[i]) for i in IDS]
    objects = [Object3D(3, "chair", (1.2, 0.4, 0.4), (0.5, 0.5, 0.9), 0.6),
               Object3D(5, "table", (2.0, 1.0, 0.4), (1.2, 0.8, 0.75), -1.0)]
    write_scene(root, "synth_prop", frames, objects, rng.random((5, 3)).astype(np.float32),
                color_format="png")
    ok, jpg = cv2.imencode(".jpg", frames[1].image[:, :, ::-1])
    assert ok
    (root / "color" / "1.png").unlink()
    (root / COLOR[1]).write_bytes(jpg.tobytes())


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict[str, bytes]:
    """The valid scene's files, relative path -> bytes."""
    root = tmp_path_factory.mktemp("base") / "scene"
    _write_base(root)
    files = {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}
    assert sorted(files) == sorted(FILES)
    return files


@pytest.fixture(scope="module")
def base_read(base, tmp_path_factory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("base_read") / "scene"
    _lay_out(root, base)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return _materialise(read_scene(root))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("examples")


@pytest.fixture(scope="module")
def example(base, workdir) -> Path:
    """The folder every example damages and restores: ``scene`` (the base, its files hard
    links to ``workdir/pristine``) and ``outside`` (what links point to). Restored rather than
    made anew: freeing written blocks (a folder, a file's old contents) takes 2 ms on a file
    system that discards them, as this machine's does."""
    _lay_out(workdir / "pristine", base)
    _link_in(workdir / "scene", workdir / "pristine", base)
    (workdir / "example").mkdir()
    (workdir / "example" / "outside").mkdir()
    (workdir / "scene").rename(workdir / "example" / "scene")
    return workdir / "example"


# --------------------------------------------------------------------------------------------
# Damage


@dataclass(frozen=True)
class Damage:
    """One change to the scene: ``kind`` applied to ``target`` (a path relative to the scene)
    with ``payload``; ``index``: the boxes2d or annotation entry it breaks."""

    kind: str
    target: str
    payload: Any = None
    index: int | None = None

    @property
    def folder_level(self) -> bool:
        return self.kind in ("remove", "link") and self.target in FOLDERS

    def frame(self) -> int | None:
        """The frame whose file this is, None for a scene-wide file."""
        top, _, name = self.target.partition("/")
        if top in ("color", "pose", "depth", "boxes2d") and name:
            return int(name.split(".")[0])
        return None

    def tokens(self) -> tuple[str, ...]:
        """What a SceneError caused by this change may name (one of them)."""
        if self.kind == "bad_box":
            return (f"{self.target}[{self.index}]",)
        if self.kind == "bad_object":
            return (f"{self.target}: objects[{self.index}]",)
        if self.kind == "odd_name":
            return (self.target,) if self.target else (self.payload,)
        names = [self.target]
        frame = self.frame()
        if self.target.startswith("color/") and frame is not None:
            names.append(f"boxes2d/{frame}.json")  # its boxes no longer fit the image
            names.append("<scene>/color: no colour frames")  # with the other one gone
        if self.target.startswith("pose/"):
            names.append("<scene>: no valid frame")  # every pose NaN or inf
        return tuple(names)

    def invalid(self) -> bool:
        """Whether the change surely breaks the contract for the file it touches (a read that
        succeeds must then have left that file's frame, or failed)."""
        reads = self.target in FILES
        if self.kind in ("bad_box", "bad_object", "deep_json"):
            return True
        if self.kind in ("inplace", "link"):
            return reads and self.payload != "copy" and not self.folder_level
        if self.kind == "replace":
            return self.target in (*COLOR.values(), *MATRICES, "depth/0.png")
        if self.kind == "matrix":
            shape = np.shape(self.payload)
            ok = {(4, 4)} if self.target.startswith("pose/") else {(3, 3), (4, 4)}
            return shape not in ok or (self.target.startswith("intrinsic/")  # K: top left 3x3
                                       and not np.isfinite(np.asarray(self.payload)[:3, :3]).all())
        if self.kind == "remove":
            return self.target in ("intrinsic/intrinsic_color.txt", "intrinsic", "color")
        return False

    def equivalent(self) -> bool:
        """Whether the contract's files stay as they were (the read must equal the base)."""
        if self.kind == "link":
            return self.payload == "copy"
        if self.kind == "odd_name":
            folder, name = self.target, self.payload
            stem, ext = os.path.splitext(name)
            is_frame = ext.lower() in FRAME_EXTENSIONS.get(folder, ()) and stem.isascii() \
                and stem.isdigit()
            return not is_frame
        return False


def _text_matrix(rows: Any) -> str:
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in rows)


SPECIAL = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e300, 1e-320, 0.0])
NUMBERS = st.floats(allow_nan=True, allow_infinity=True) | SPECIAL


@st.composite
def matrices(draw) -> list[list[float]]:
    if draw(st.booleans()):  # the right shape, some entries replaced
        base = (np.eye(4) if draw(st.booleans()) else _pose(0.3, (1.0, 2.0, 3.0))).tolist()
        for _ in range(draw(st.integers(1, 4))):
            base[draw(st.integers(0, 3))][draw(st.integers(0, 3))] = draw(NUMBERS)
        return base
    rows, cols = draw(st.integers(0, 5)), draw(st.integers(1, 5))
    return [[draw(NUMBERS) for _ in range(cols)] for _ in range(rows)]


NON_TEXT = (st.none() | st.booleans() | st.integers() | st.floats()
            | st.sampled_from([10**400, -(10**400), 2**64, math.nan, math.inf]))
JSON_LEAVES = NON_TEXT | st.text(max_size=8)
JSON = st.recursive(JSON_LEAVES, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=12)
NOT_A_CLASS = (st.text(max_size=12).filter(lambda s: s not in CLASSES) | NON_TEXT
               | st.lists(st.just("chair"), min_size=1, max_size=2))
NOT_NUMBERS = st.sampled_from(["1234", "abc", {"x0": 1}, [[1, 2]], None, "", 10**400,
                               [1, 2, 3], [1, 2, 3, 4, 5], [1, "a", 3, 4], math.nan])


@st.composite
def broken_box(draw) -> tuple[str, Any]:
    """A (field, value) that breaks one box of a 16x12 image."""
    w, h = SIZE
    field = draw(st.sampled_from(["label", "bbox_outside", "bbox_empty", "bbox_bad", "score",
                                  "missing", "not_object"]))
    if field == "label":
        return field, draw(NOT_A_CLASS)
    if field == "bbox_outside":
        x0 = draw(st.floats(-1e6, -0.6) | st.floats(0, 4))
        far = draw(st.floats(w + 0.6, 1e9))
        return field, [x0, 1.0, far, h - 1.0] if draw(st.booleans()) else [1.0, x0, 9.0, h + far]
    if field == "bbox_empty":
        a = draw(st.floats(0, 12))
        return field, [a, 1.0, a - draw(st.floats(0, 5)), 5.0]
    if field == "bbox_bad":
        return field, draw(NOT_NUMBERS)
    if field == "score":
        return field, draw(st.floats(1.0001, 1e9) | st.floats(-1e9, -0.0001)
                           | st.sampled_from([math.nan, math.inf, "high", [0.5]]))
    if field == "missing":
        return field, draw(st.sampled_from(["label", "bbox"]))
    return field, draw(JSON_LEAVES | st.lists(JSON_LEAVES, max_size=3))


@st.composite
def broken_object(draw) -> tuple[str, Any]:
    """A (field, value) that breaks one ground-truth object."""
    field = draw(st.sampled_from(["label", "center", "size", "yaw", "id", "missing",
                                  "not_object"]))
    if field == "label":
        return field, draw(NOT_A_CLASS)
    if field in ("center", "size"):
        bad = NOT_NUMBERS.filter(lambda v: v != [1, 2, 3]) | st.lists(
            st.floats(0.1, 1), min_size=0, max_size=2)
        if field == "size":
            bad = bad | st.just([0.5, 0.0, 0.5]) | st.just([-1.0, 1.0, 1.0])
        return field, draw(bad)
    if field == "yaw":
        return field, draw(st.sampled_from([math.nan, math.inf, "north", [0.1], None, 10**400]))
    if field == "id":
        return field, draw(st.sampled_from([math.inf, math.nan, "x", [3], None]))
    if field == "missing":
        return field, draw(st.sampled_from(["id", "label", "center", "size", "yaw"]))
    return field, draw(JSON_LEAVES)


ODD_NAMES = (st.text(st.characters(exclude_characters="/\0", exclude_categories=("Cs",)),
                     min_size=1, max_size=40)
             | st.text(st.sampled_from("0123456789١٢३൪߁"), min_size=1, max_size=6)
             | st.integers(0, 10**6).map(str) | st.integers(0, 10).map(lambda n: "0" * n + "1")
             | st.integers(150, 250).map(lambda n: "é" * (n // 2)))
ODD_EXTENSIONS = st.sampled_from([".png", ".jpg", ".JPG", ".txt", ".json", "", ".pNg", ".ply"])


def _fit_name(stem: str, ext: str) -> str:
    name = stem + ext
    while len(name.encode("utf-8")) > 250:
        stem = stem[:-1]
        name = stem + ext
    return name if name not in (".", "..") else name + "_"


def damages() -> st.SearchStrategy[Damage]:
    files, jsons = st.sampled_from(FILES), st.sampled_from(["boxes2d/0.json", "boxes2d/1.json",
                                                            "annotation.json"])
    return st.one_of(
        st.builds(Damage, st.just("truncate"), files, st.floats(0, 1)),
        st.builds(Damage, st.just("overwrite"), files,
                  st.tuples(st.floats(0, 1), st.binary(min_size=1, max_size=32))),
        st.builds(Damage, st.just("replace"), files, st.binary(max_size=64)),
        st.builds(Damage, st.just("image"), st.sampled_from(list(COLOR.values())),
                  st.tuples(st.integers(1, 40), st.integers(1, 40),
                            st.sampled_from([".png", ".jpg"]))),
        st.builds(Damage, st.just("matrix"), st.sampled_from(MATRICES), matrices()),
        st.builds(Damage, st.just("text"), st.sampled_from((*MATRICES, "boxes2d/0.json",
                                                            "annotation.json")),
                  st.text(max_size=80)),
        st.builds(Damage, st.just("json"), jsons, JSON),
        st.builds(Damage, st.just("deep_json"), jsons, st.integers(2, 200_000)),
        st.builds(Damage, st.just("bad_box"), st.sampled_from(["boxes2d/0.json",
                                                               "boxes2d/1.json"]),
                  broken_box(), st.integers(0, 2)),
        st.builds(Damage, st.just("bad_object"), st.just("annotation.json"), broken_object(),
                  st.integers(0, 2)),
        st.builds(Damage, st.just("remove"), st.sampled_from((*FILES, *FOLDERS))),
        st.builds(Damage, st.just("link"), st.sampled_from((*FILES, *FOLDERS)),
                  st.sampled_from(["copy", "garbage", "fifo", "dir", "dangling", "devnull"])),
        st.builds(Damage, st.just("inplace"), files, st.sampled_from(["dir", "fifo"])),
        st.builds(Damage, st.just("odd_name"), st.sampled_from(["", *FOLDERS]),
                  st.builds(_fit_name, ODD_NAMES, ODD_EXTENSIONS)),
    )


def _apply(d: Damage, scene: Path, outside: Path, base: dict[str, bytes]) -> None:
    """Make the change. A file of the scene is a hard link to the pristine copy, so a changed
    file is always a new one in its place, never written through the link."""
    path = scene / d.target
    data = base.get(d.target, b"")
    if d.kind == "remove":
        _remove(path)
    elif d.kind == "link":
        _link_out(path, d.payload, outside / d.target.replace("/", "_"))
    elif d.kind == "inplace":
        path.unlink()
        path.mkdir() if d.payload == "dir" else os.mkfifo(path)
    elif d.kind == "odd_name":
        extra = path / d.payload
        if not (extra.exists() or extra.is_symlink()):  # a name of the scene's own stays its
            extra.write_bytes(b"\x89PNG not really")
    else:
        new = _damaged_bytes(d, data)
        path.unlink()
        path.write_bytes(new)


def _damaged_bytes(d: Damage, data: bytes) -> bytes:
    if d.kind == "truncate":
        return data[: int(len(data) * d.payload)]
    if d.kind == "overwrite":
        at, junk = d.payload
        i = int(len(data) * at)
        return data[:i] + junk + data[i + len(junk):]
    if d.kind == "replace":
        return d.payload
    if d.kind == "image":
        w, h, ext = d.payload
        ok, buf = cv2.imencode(ext, np.full((h, w, 3), 90, np.uint8))
        assert ok
        return buf.tobytes()
    if d.kind == "matrix":
        text = _text_matrix(d.payload)
    elif d.kind == "text":
        text = d.payload
    elif d.kind == "json":
        text = json.dumps(d.payload)
    elif d.kind == "deep_json":
        text = "[" * d.payload + "]" * d.payload
    elif d.kind in ("bad_box", "bad_object"):
        text = json.dumps(_broken_json(d, json.loads(data)))
    else:
        raise AssertionError(d.kind)
    return text.encode("utf-8")


def _broken_json(d: Damage, data: Any) -> Any:
    field, value = d.payload
    if d.kind == "bad_box":
        items = data
    else:
        items = data["objects"]
    i = d.index  # at most len(items): an entry of the base, or one more
    item = dict(items[i]) if i < len(items) else (
        {"label": "chair", "bbox": [1, 1, 4, 4]} if d.kind == "bad_box" else
        {"id": 9, "label": "bed", "center": [0, 0, 0], "size": [1, 1, 1], "yaw": 0.0})
    if field == "not_object":
        item = value
    elif field == "missing":
        item.pop(value, None)
    else:
        item[field.split("_")[0]] = value
    items[i:i + 1] = [item]
    return data


def _link_out(path: Path, what: str, target: Path) -> None:
    if what == "copy":
        shutil.copytree(path, target) if path.is_dir() else shutil.copyfile(path, target)
    elif what == "garbage":
        target.write_bytes(b"\x00garbage\xff" * 3)
    elif what == "fifo":
        os.mkfifo(target)
    elif what == "dir":
        target.mkdir()
    elif what == "devnull":
        target = Path(os.devnull)
    shutil.rmtree(path) if path.is_dir() else path.unlink()
    path.symlink_to(target)


# --------------------------------------------------------------------------------------------
# Reading


class ReaderHang(BaseException):
    """The reader did not return within HANG_SECONDS (a BaseException, so that no ``except
    Exception`` in the reader can swallow it)."""


@contextmanager
def watchdog(seconds: float) -> Iterator[None]:
    """Raise ReaderHang in the block after ``seconds`` (SIGALRM interrupts a blocking open or
    read), and fail when it fired even if something caught it."""
    fired = []

    def fire(signum, frame):
        fired.append(signum)
        raise ReaderHang(f"the reader blocked for {seconds} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert not fired, f"the reader blocked for {seconds} s"


def _materialise(scene: Scene) -> dict[str, Any]:
    """Everything a detector takes from the scene, decoded."""
    frames = []
    for f in scene.frames:
        color = f.color()
        assert color.dtype == np.uint8 and color.shape == (f.image_size[1], f.image_size[0], 3)
        depth = f.depth_m()
        assert depth is None or (depth.dtype == np.float32 and depth.ndim == 2
                                 and (depth >= 0).all())
        frames.append((f.frame_id, f.K, f.pose, f.image_size, color, depth, f.depth_K,
                       f.boxes2d))
    points = scene.scene_points()
    assert points is None or (points.ndim == 2 and points.shape[1] == 3)
    return {"scene_id": scene.scene_id, "frames": frames, "objects": scene.objects,
            "skipped": scene.skipped, "points": points, "meshes": dict(scene.mesh_paths)}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                and a.shape == b.shape and bool(np.array_equal(a, b)))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def _snapshot(folder: Path) -> dict[str, tuple[int, int, int]]:
    out = {}
    for top, dirs, files in os.walk(folder):
        for name in dirs + files:
            st_ = os.lstat(os.path.join(top, name))
            out[os.path.relpath(os.path.join(top, name), folder)] = (
                st_.st_mode, st_.st_size, st_.st_mtime_ns)
    return out


@PROPERTY
@given(changes=st.lists(damages(), min_size=1, max_size=3, unique_by=lambda d: d.target),
       scene_name=st.sampled_from(["scene"]) | st.builds(_fit_name, ODD_NAMES, st.just("")))
def test_read_scene_on_damaged_scenes_fails_only_with_a_scene_error_naming_the_file(
        base, base_read, example, changes, scene_name):
    outside = example / "outside"
    scene = example / (scene_name if scene_name != outside.name else "scene")
    (example / "scene").rename(scene)  # the scene's own name may be any
    try:
        folders = {d.target for d in changes if d.folder_level}
        changes = [d for d in changes  # a damaged folder takes what was inside with it
                   if d.folder_level or d.target.split("/")[0] not in folders or d.target == ""]
        for d in sorted(changes, key=lambda d: d.folder_level):
            _apply(d, scene, outside, base)
        before = _snapshot(example)
        with warnings.catch_warnings(record=True) as caught, watchdog(HANG_SECONDS):
            warnings.simplefilter("always")
            try:
                got: dict[str, Any] | SceneError = _materialise(read_scene(scene))
            except SceneError as exc:
                got = exc
        assert _snapshot(example) == before, "the reader wrote into the example's folder"
        scene_warnings = [str(w.message) for w in caught if issubclass(w.category, SceneWarning)]
        for d in changes:
            event(f"{d.kind}: {'SceneError' if isinstance(got, SceneError) else 'read'}")
        _check(got, changes, scene, scene_warnings, base_read)
    finally:
        _restore(scene, outside, changes, base)
        scene.rename(example / "scene")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _link_in(root: Path, pristine: Path, rels: Any) -> None:
    for rel in rels:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        os.link(pristine / rel, root / rel)


def _restore(scene: Path, outside: Path, changes: list[Damage], base: dict[str, bytes]) -> None:
    """Undo ``changes``: each target a link to its pristine file again, the extra files gone,
    nothing left outside; then check that the scene is the base, file for file."""
    pristine = scene.parent.parent / "pristine"
    for d in changes:
        path = scene / d.target
        if d.kind == "odd_name":
            if os.path.join(d.target, d.payload) not in base:
                _remove(path / d.payload)
            continue
        _remove(path)
        prefix = f"{d.target}/" if d.folder_level else None
        _link_in(scene, pristine, [rel for rel in base
                                   if rel == d.target or (prefix and rel.startswith(prefix))])
    for entry in outside.iterdir():
        _remove(entry)
    now = {str(p.relative_to(scene)): p.lstat().st_ino for p in scene.rglob("*")
           if not p.is_dir() or p.is_symlink()}
    assert now == {rel: (pristine / rel).stat().st_ino for rel in base}
    assert all((pristine / rel).stat().st_size == len(data) for rel, data in base.items())


def _lay_out(root: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)


def _check(got: dict[str, Any] | SceneError, changes: list[Damage], scene: Path,
           scene_warnings: list[str], base_read: dict[str, Any]) -> None:
    damaged_poses = {d.frame() for d in changes if d.target.startswith("pose/")}
    for message in scene_warnings:
        assert any(f"pose/{k}.txt: pose holds NaN or inf" in message for k in damaged_poses), (
            message)
    if isinstance(got, SceneError):
        message = str(got).replace(str(scene), "<scene>")
        tokens = [t for d in changes for t in d.tokens()]
        assert any(t in message for t in tokens), f"{message!r} names none of {tokens}"
        return
    kept = {frame[0] for frame in got["frames"]}
    skipped = {s.frame_id for s in got["skipped"]}
    assert skipped <= damaged_poses and len(scene_warnings) == len(skipped)
    for d in changes:
        if d.kind == "matrix" and d.target.startswith("pose/") and np.shape(d.payload) == (4, 4):
            if not np.isfinite(d.payload).all():
                assert d.frame() not in kept, f"{d.target} holds NaN or inf, yet was used"
        if not d.invalid():
            continue
        frame = d.frame()
        assert frame is not None, f"{d} breaks the scene, yet the read succeeded"
        lost = kept | skipped if d.target.startswith("pose/") else kept
        assert frame not in lost, f"{d} breaks frame {frame}, yet the read kept it"
    if all(d.equivalent() for d in changes):
        assert _same(got, base_read), "a change outside the contract's files changed the read"


@PROPERTY
@given(name=st.text(st.characters(exclude_characters="/", exclude_categories=("Cs",)),
                   min_size=1, max_size=300)
       | st.integers(256, 5000).map(lambda n: "x" * n))
def test_read_scene_on_a_path_that_is_no_scene_raises_a_scene_error(workdir, name):
    with pytest.raises(SceneError) as info:
        read_scene(workdir / "missing" / name)
    assert str(workdir / "missing") in str(info.value)
