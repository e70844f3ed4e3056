"""Which 2D detector the front ends use (``scatterdet detect``, ``batch``, ``serve``): the
three flags ``--detector2d``, ``--detector2d-classes`` and ``--detector2d-threshold``, checked
once into a :class:`Detector2DChoice` of plain values.

    choice = choice_of_args(args)                # the flags, checked; errors name the flag
    adapter = choice.check()                     # builds the user's detector once (or None)
    detector = Detector(bundle, **choice.detector_kwargs(adapter))

A choice is picklable and JSON-ready (:meth:`Detector2DChoice.to_dict`), so the engines that
build their Detector in another process (the batch workers, Ray actors, the server's
workers) get the choice and build the adapter there. Imports only the standard library until
:meth:`Detector2DChoice.check` or :func:`detector2d_choice` runs.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

WORDS = ("bundle", "none")
"""The words ``--detector2d`` takes besides a path: the bundle's own 2D detector stage (the
default; whole images where the bundle has none), or no 2D detector (whole images)."""


@dataclass(frozen=True)
class Detector2DChoice:
    """What finds 2D boxes in frames that come without them, as plain values.

    detector: "bundle", "none" or the absolute path of an ONNX 2D detector; classes: its
    label -> class-name map with str keys (digit strings are class indices), None: the
    adapter's default (COCO, or the file's ``names``); threshold: the least score of its
    boxes in [0, 1], None: the adapter's default. Build it with :func:`detector2d_choice`.
    """

    detector: str = "bundle"
    classes: dict[str, str] | None = None
    threshold: float | None = None

    @property
    def is_user(self) -> bool:
        """Whether the choice names a detector of the user's own (an ONNX file)."""
        return self.detector not in WORDS

    def to_dict(self) -> dict[str, Any]:
        return {"detector": self.detector, "classes": self.classes, "threshold": self.threshold}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Detector2DChoice:
        """Inverse of :meth:`to_dict`, checked again (a worker's config)."""
        classes = data.get("classes")
        return detector2d_choice(str(data.get("detector", "bundle")),
                                 None if classes is None else json.dumps(classes),
                                 data.get("threshold"))

    def detector_kwargs(self, adapter: Any = None) -> dict[str, Any]:
        """``sdk.Detector`` keywords of this choice: ``adapter`` (what :meth:`check` built)
        when given, else the plain values (the Detector builds the adapter)."""
        if adapter is not None:
            return {"detector2d": adapter}
        if not self.is_user:
            return {"detector2d": None if self.detector == "none" else "bundle"}
        return {"detector2d": self.detector,
                "detector2d_classes": None if self.classes is None else json.dumps(self.classes),
                "detector2d_threshold": self.threshold}

    def check(self) -> Any:
        """Build the user's 2D detector (an ``sdk.detector2d`` adapter) once, or None for
        "bundle" and "none": a bad ONNX file fails here with a ValueError naming the flag,
        before any worker starts."""
        if not self.is_user:
            return None
        from sdk.detector2d import as_detector2d, load_class_map

        try:
            class_map = (None if self.classes is None
                         else load_class_map(json.dumps(self.classes)))
            return as_detector2d(self.detector, class_map=class_map,
                                 score_threshold=self.threshold)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"--detector2d: {exc}") from None


def detector2d_choice(detector: str | None = "bundle", classes: str | None = None,
                      threshold: float | None = None) -> Detector2DChoice:
    """The checked choice of the three flags' values: detector "bundle" (also None), "none"
    or a path to an ONNX file; classes a JSON file, a JSON object string or "coco"
    (``sdk.detector2d.load_class_map``); threshold in [0, 1]. A ValueError names the flag."""
    word = "bundle" if detector is None else str(detector).strip()
    if not word:
        raise ValueError("--detector2d is empty: give bundle, none or the path of an ONNX "
                         "2D detector")
    user = word.lower() not in WORDS
    for flag, value in (("--detector2d-classes", classes),
                        ("--detector2d-threshold", threshold)):
        if value is not None and not user:
            raise ValueError(f"{flag} configures a 2D detector of your own: it needs "
                             f"--detector2d PATH (an ONNX file), not {word!r}")
    if not user:
        return Detector2DChoice(detector=word.lower())
    path = Path(word).expanduser()
    if not path.is_file():
        raise ValueError(f"--detector2d {word}: no such file (give the path of an ONNX 2D "
                         f"detector, or one of the words {' / '.join(WORDS)})")
    if threshold is not None:
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)):
            raise ValueError(f"--detector2d-threshold must be a number in [0, 1], got "
                             f"{threshold!r}")
        if not 0.0 <= float(threshold) <= 1.0:
            raise ValueError(f"--detector2d-threshold must lie in [0, 1], got {threshold}")
    class_map = None
    if classes is not None:
        from sdk.detector2d import load_class_map

        try:
            loaded = load_class_map(classes)
        except (TypeError, ValueError) as exc:
            why = str(exc).removeprefix("detector2d classes: ")
            raise ValueError(f"--detector2d-classes: {why}") from None
        class_map = None if loaded is None else {str(k): v for k, v in loaded.items()}
    return Detector2DChoice(detector=str(path.resolve()), classes=class_map,
                            threshold=None if threshold is None else float(threshold))


def add_detector2d_arguments(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """The three flags (read back by :func:`choice_of_args`)."""
    p.add_argument("--detector2d", metavar="PATH", default="bundle",
                   help="what finds 2D boxes in frames that have none: bundle (the bundle's "
                        "own 2D detector where it has one, else whole images; the default), "
                        "none (whole images), or the path of an ONNX 2D detector of your own "
                        "(a YOLO export or a torchvision-style boxes/labels/scores graph); 2D "
                        "boxes given with the frames always win")
    p.add_argument("--detector2d-classes", metavar="MAP",
                   help="your detector's label -> class-name map: a JSON file, a JSON object "
                        "string ('{\"62\": \"chair\"}', digit keys are class indices) or coco "
                        "(the default: COCO names, or the ONNX file's names)")
    p.add_argument("--detector2d-threshold", metavar="T", type=float,
                   help="least score of your detector's boxes, in [0, 1] (default 0.3)")


def choice_of_args(args: argparse.Namespace) -> Detector2DChoice:
    """The checked choice of parsed :func:`add_detector2d_arguments` flags."""
    return detector2d_choice(args.detector2d, args.detector2d_classes, args.detector2d_threshold)
