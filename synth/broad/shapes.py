"""Drawing an object of a class in the broad style: one of the broad grammars of
``seating``, ``surfaces``, ``storage`` and ``vessels``, or a classic family
(``synth.shapes``) re-dressed in broad materials; then stretched a little along each axis.

The grammar of a shape is the first token of its ``variant`` (:func:`grammar`): a broad
grammar's name ("cantilever", "armchair", ...) or the classic family's first choice
("four_legs", "round_pedestal", ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from synth.broad.materials import redress
from synth.broad.seating import BEDS, CHAIRS, SOFAS
from synth.broad.storage import BOOKSHELVES, CABINETS
from synth.broad.surfaces import MONITORS, TABLES
from synth.broad.vessels import BATHTUBS, TRASHBINS
from synth.shapes import CLASSES, ShapeMesh, make_shape

Builder = Callable[[np.random.Generator], ShapeMesh]

BROAD_GRAMMARS: dict[str, tuple[Builder, ...]] = {
    "chair": CHAIRS,
    "table": TABLES,
    "monitor": MONITORS,
    "sofa": SOFAS,
    "bed": BEDS,
    "trashbin": TRASHBINS,
    "bathtub": BATHTUBS,
    "bookshelf": BOOKSHELVES,
    "cabinet": CABINETS,
}
"""The broad grammars of each class of the contract, in its order."""
CLASSIC_SHARE = 0.3
"""Probability that an object is a classic family, re-dressed, rather than a broad grammar."""
STRETCH = (0.92, 1.08)
"""Range of the independent scale factor applied along each of the shape's axes."""


def grammar(shape: ShapeMesh) -> str:
    """The grammar (family) a shape was drawn from: the first token of its variant."""
    return shape.variant.split("/", 1)[0]


def make_broad_shape(label: str, rng: np.random.Generator) -> ShapeMesh:
    """Draw one object of class ``label`` in the broad style; ValueError for a label outside
    CLASSES. The mesh keeps the ShapeMesh conventions (tight box centred on z, bottom at 0)."""
    if label not in BROAD_GRAMMARS:
        raise ValueError(f"unknown class {label!r}; expected one of {', '.join(CLASSES)}")
    if rng.random() < CLASSIC_SHARE:
        shape = redress(make_shape(label, rng), rng)
        if label == "cabinet":  # every classic cabinet has a flat top that can carry things
            shape = dataclasses.replace(shape, top="rect")
    else:
        options = BROAD_GRAMMARS[label]
        shape = options[int(rng.integers(len(options)))](rng)
    scale = rng.uniform(*STRETCH, 3)
    return dataclasses.replace(shape, vertices=shape.vertices * scale)
