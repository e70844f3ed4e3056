"""Synthetic ScanNet-like scenes for training and testing ScatterDet (torch-free).

Procedural rooms furnished with objects of the nine classes, scanned by a handheld camera
and rendered by Embree ray casting (no OpenGL); written in the scene layout of FORMAT.md
through ``runtime.scene.write_scene``.

Modules, one per stage: ``materials`` (colours, procedural textures), ``shapes`` (the mesh
family of each class), ``room`` (shell and fittings), ``camera`` (intrinsics, scan path),
``layout`` (placement without interpenetration), ``render`` (ray casting, colour, depth,
instance mask), ``assemble`` (2D and 3D boxes, surface samples: the scene in memory),
``generate`` (scenes and datasets), ``cli`` (``scatterdet synth``).

Two styles: ``classic`` (the default; what every existing dataset holds, frozen bit for bit)
and ``broad`` (the package ``synth.broad``: many furniture grammars, materials, lights,
cameras and sensors, clutter that is no class, L-shaped rooms). See docs/SYNTH.md.

    from synth import generate_scene, generate_dataset
    scene = generate_scene(seed=0, frames=50, size=(320, 240))
    broad = generate_scene(seed=0, style="broad")
    summary = generate_dataset(Path("data/synth"), scenes=300, seed=0, style="broad")
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from synth.generate import DatasetSummary, GeneratedScene, generate_dataset, generate_scene

__all__ = ["DatasetSummary", "GeneratedScene", "generate_dataset", "generate_scene"]


def __getattr__(name: str) -> Any:
    # Lazy, so that ``import synth.cli`` (for ``scatterdet --help``) stays light.
    if name in __all__:
        from synth import generate

        return getattr(generate, name)
    raise AttributeError(f"module 'synth' has no attribute {name!r}")
