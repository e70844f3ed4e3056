"""Property tests of how a batch finds its scenes: ``sdk.batch.list_scenes`` on random
folders of scenes, text listings and Parquet listings.

- A folder: entries of random names (unicode, very long, hidden, not UTF-8, id-like), each a
  link to a folder, to a file, to nothing or to the job's output folder, beside the output
  folder itself; the scenes must be exactly the entries that are folders, not hidden and not
  the output folder (nor a link to it), sorted by name.
- A text listing: random lines (unicode, NUL, comments, blanks, ``.``, ``..``, absolute and
  relative paths, carriage returns, very long names), or bytes that are not UTF-8; the scenes
  must be its path lines in order, relative ones taken from the listing's folder.
- A Parquet listing: random columns and values (strings, nulls, numbers, bytes), or garbage.

1,000 examples in all: 400 folders, 300 text listings, 300 Parquet listings.

Each gives those scenes, every id its path's last part, unique, and short enough for the result
files' names, or a ValueError naming the source; never another exception, never a write.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from sdk.batch import MAX_SCENE_ID_BYTES, SceneTask, list_scenes

PROPERTY = settings(settings.get_profile("property"))  # tests/conftest.py

NAMES = (st.text(st.characters(exclude_characters="/\0", exclude_categories=("Cs",)),
                 min_size=1, max_size=30)
         | st.integers(150, 255).map(lambda n: "s" * n)
         | st.sampled_from(["scene_00", ".hidden", "..x", "color", "out", "é" * 116, "a b"]))
KINDS = st.sampled_from(["folder", "file", "nothing", "out"])


@pytest.fixture(scope="module")
def place(tmp_path_factory) -> dict[str, Path]:
    """A folder of scenes with the job's output folder in it, a folder and a file for links to
    point at, and a folder for listing files. Entries come and go as symbolic links, whose
    removal frees no blocks (folders would: 2 ms each on this machine's file system)."""
    root = tmp_path_factory.mktemp("listing")
    dirs = {name: root / name for name in ("scans", "target", "listings")}
    for d in dirs.values():
        d.mkdir()
    (dirs["scans"] / "out").mkdir()
    (root / "file").write_text("not a scene")
    return {**dirs, "out": dirs["scans"] / "out", "file": root / "file", "root": root}


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for top, dirs, files in os.walk(folder):
        for name in dirs + files:
            st_ = os.lstat(os.path.join(top, name))
            out[os.path.join(top, name)] = (st_.st_mode, st_.st_mtime_ns)
    return out


NOT_UTF8 = st.sampled_from([b"\xff", b"scene_\xe9", b"\xc3(", b"\x80abc"])  # file names
ENTRIES = st.dictionaries(NAMES | NOT_UTF8, KINDS, max_size=6)


def _check_folder(place: dict[str, Path], entries: dict[Any, str], exclude_as: str) -> None:
    scans, out = place["scans"], place["out"]
    made = []
    for name, kind in entries.items():
        link = os.path.join(os.fsencode(scans) if isinstance(name, bytes) else scans, name)
        if os.path.lexists(link):
            continue  # "out" is the output folder itself
        target = {"folder": place["target"], "file": place["file"], "nothing": scans / "gone",
                  "out": out}[kind]
        os.symlink(target, link)
        made.append((link, kind))
    exclude: Any = {"path": out, "relative": os.path.relpath(out), "none": None,
                    "link": place["root"] / "out_link"}[exclude_as]
    if exclude_as == "link" and not os.path.lexists(exclude):
        os.symlink(out, exclude)
    listed = sorted(os.fsdecode(os.path.basename(link)) for link, kind in made
                    if (kind == "folder" or (kind == "out" and exclude is None))
                    and not os.fsdecode(os.path.basename(link)).startswith("."))
    if exclude is None:
        listed = sorted([*listed, "out"])
    before = _tree(place["root"])
    try:
        try:
            tasks = list_scenes(scans, exclude=exclude)
        except ValueError as exc:
            event("folder: ValueError")
            message = str(exc)
            assert message.startswith(f"{scans}: "), message
            unfit = [n for n in listed if not _fits(n)]
            has_color = any(os.fsdecode(os.path.basename(link)) == "color"
                            and kind in ("folder", "out") for link, kind in made)
            assert (has_color and "is a scene itself" in message) or (
                not listed and "holds no scene directories" in message) or any(
                repr(n[:40])[:-1] in message for n in unfit), message
            return
        event(f"folder: {len(tasks)} scenes")
        assert "color" not in (os.fsdecode(os.path.basename(link)) for link, kind in made
                               if kind in ("folder", "out")), "a scene listed as scenes"
        assert [t.scene_id for t in tasks] == listed
        assert all(t.path == str(scans / t.scene_id) for t in tasks)
        _check_ids(tasks)
    finally:
        after = _tree(place["root"])
        for link, _ in made:
            os.unlink(link)
        assert after == before, "listing wrote something"


def _fits(name: str) -> bool:
    try:
        return len(name.encode("utf-8")) <= MAX_SCENE_ID_BYTES
    except UnicodeEncodeError:
        return False


def _check_ids(tasks: list[SceneTask]) -> None:
    ids = [t.scene_id for t in tasks]
    assert len(set(ids)) == len(ids)
    for t in tasks:
        assert t.scene_id == Path(t.path).name and t.scene_id not in ("", ".", "..")
        assert "\0" not in t.path and len(t.scene_id.encode("utf-8")) <= MAX_SCENE_ID_BYTES


PLAUSIBLE = st.builds("{}{}_{:02d}{}".format, st.sampled_from(["", "./", "../scans/", "/data/"]),
                      st.sampled_from(["scene", "scène", "s"]), st.integers(0, 99),
                      st.sampled_from(["", "/", "  "]))
ODD_LINES = st.sampled_from(["", "   ", "# a comment", ".", "..", "/", "a\0b", "scene\r",
                             "s" * 250, "é" * 120, "dup", "x/dup"])
LINES = (PLAUSIBLE | PLAUSIBLE | PLAUSIBLE | ODD_LINES
         | st.text(st.characters(exclude_categories=("Cs",)), max_size=40))


def _list_file(place: dict[str, Path], listing: Path, data: bytes) -> list[SceneTask] | None:
    """list_scenes of a listing file holding ``data``: its scenes, or None after a ValueError
    that names the file; nothing written either way."""
    listing.unlink(missing_ok=True)
    listing.write_bytes(data)
    kind = listing.suffix[1:]
    before = _tree(place["root"])
    try:
        tasks = list_scenes(listing)
    except ValueError as exc:
        event(f"{kind}: ValueError")
        assert str(listing) in str(exc)
        return None
    finally:
        assert _tree(place["root"]) == before, "listing wrote something"
    event(f"{kind}: {len(tasks)} scenes")
    _check_ids(tasks)
    return tasks


def _paths(listing: Path, entries: list[str]) -> list[str]:
    """The scene paths of a listing's entries: relative ones from the listing's folder."""
    return [s if Path(s).is_absolute() else str(listing.parent / s)
            for s in (e.strip() for e in entries)]


def _check_text(place: dict[str, Path], lines: list[str], newline: str,
                garbage: bytes | None) -> None:
    listing = place["listings"] / "scenes.txt"
    data = garbage if garbage is not None else newline.join(lines).encode("utf-8")
    tasks = _list_file(place, listing, data)
    if tasks is not None:
        kept = [s for s in (line.strip() for line in data.decode("utf-8").splitlines())
                if s and not s.startswith("#")]
        assert [t.path for t in tasks] == _paths(listing, kept)


VALUES = (PLAUSIBLE | PLAUSIBLE | PLAUSIBLE | st.none() | st.integers(-5, 5)
          | st.binary(max_size=6) | LINES)
COLUMNS = st.just({"path": "string"}) | st.dictionaries(
    st.sampled_from(["path", "site", "scene", "Path"]),
    st.sampled_from(["string", "string", "int64", "binary", "mixed"]), min_size=0, max_size=3)


def _check_parquet(place: dict[str, Path], columns: dict[str, str], rows: list[tuple],
                   garbage: bytes | None) -> None:
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    listing = place["listings"] / "scenes.parquet"
    expected = None
    if garbage is not None:
        data = garbage
    else:
        arrays = {}
        for k, (name, kind) in enumerate(columns.items()):
            values = [r[k] for r in rows]
            if kind == "string":
                values = [v if isinstance(v, str) or v is None else str(v) for v in values]
            elif kind == "int64":
                values = [v if isinstance(v, int) else None for v in values]
            elif kind == "binary":
                values = [v if isinstance(v, bytes) or v is None else str(v).encode()
                          for v in values]
            else:
                values = [v if isinstance(v, str) else None for v in values]
            arrays[name] = values
        try:
            table = pa.table(arrays) if arrays else pa.table({})
        except (pa.ArrowException, UnicodeEncodeError):
            return  # a table pyarrow itself cannot make is no listing
        buf = io.BytesIO()
        pq.write_table(table, buf)
        data = buf.getvalue()
        column = "path" if "path" in arrays else (next(iter(arrays)) if len(arrays) == 1 else None)
        expected = arrays.get(column) if column else None
    tasks = _list_file(place, listing, data)
    if tasks is not None:
        assert expected is not None and all(isinstance(v, str) for v in expected)
        assert [t.path for t in tasks] == _paths(listing, expected)


# 1,000 examples over the three sources, the most for the folder, whose names vary most
@settings(PROPERTY, max_examples=400)
@given(entries=ENTRIES, exclude_as=st.sampled_from(["path", "relative", "link", "none"]))
def test_a_folder_lists_its_subfolders_but_not_the_output_folder(place, entries, exclude_as):
    _check_folder(place, entries, exclude_as)


@settings(PROPERTY, max_examples=300)
@given(lines=st.lists(LINES, max_size=5), newline=st.sampled_from(["\n", "\r\n"]),
       garbage=st.none() | st.none() | st.binary(max_size=40))
def test_a_text_listing_lists_its_path_lines_in_order(place, lines, newline, garbage):
    _check_text(place, lines, newline, garbage)


@settings(PROPERTY, max_examples=300)
@given(columns=COLUMNS, rows=st.lists(st.tuples(VALUES, VALUES, VALUES), max_size=5),
       garbage=st.none() | st.none() | st.binary(max_size=64))
def test_a_parquet_listing_lists_its_path_column(place, columns, rows, garbage):
    _check_parquet(place, columns, rows, garbage)
