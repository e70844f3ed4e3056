"""Shared small synthetic scenes for the synth tests (few frames, small images: fast)."""

from __future__ import annotations

import pytest

from synth.generate import GeneratedScene, generate_scene

SMALL_SIZE = (160, 120)
SMALL_FRAMES = 8


@pytest.fixture(scope="session")
def small_scene() -> GeneratedScene:
    return generate_scene(7, frames=SMALL_FRAMES, size=SMALL_SIZE, scene_points=20_000)


@pytest.fixture(scope="session")
def small_scenes() -> list[GeneratedScene]:
    return [generate_scene(s, frames=6, size=SMALL_SIZE, scene_points=5_000) for s in (1, 2, 3)]


@pytest.fixture(scope="session")
def broad_scene() -> GeneratedScene:
    return generate_scene(
        3, frames=SMALL_FRAMES, size=SMALL_SIZE, scene_points=20_000, style="broad"
    )


@pytest.fixture(scope="session")
def broad_layouts():
    """Broad layouts (no rendering) of seeds 0..39."""
    from synth.broad.scene import broad_layout

    return [broad_layout(s) for s in range(40)]
