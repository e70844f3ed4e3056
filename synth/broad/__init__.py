"""The ``broad`` style of synthetic scenes: far more variety than ``classic``, same contract.

So that what a model learns from appearance holds beyond one generator, every scene draws
its own furniture grammars, materials, lights, camera and sensor, and fills the room with
things that are no class. Modules, one per stage (the classic modules are reused where the
step is the same, never copied):

- ``textures``: a larger bank of texture families (wood grains, floors, fabrics, patterns,
  stone, metal, ...); ``materials``: the palettes that draw materials over it;
- ``parts``: primitives and parts the grammars share (rods, ellipsoids, legs, handles);
- ``seating``, ``surfaces``, ``storage``, ``vessels``: further mesh grammars of the nine
  classes (chairs, sofas, beds; tables, monitors; bookshelves, cabinets; bins, bathtubs), and
  ``shapes``, which draws an object from them or from the classic families, re-dressed;
- ``room``: rectangular, L-shaped and notched rooms with varied walls, floors, windows, doors;
- ``camera``: heights 1.0-1.8 m, loop / figure-eight / walk / pan paths, kept inside the room;
- ``clutter``: boxes, plants, lamps, rugs, pictures, doors, curtains, items on tops: rendered
  and in depth, never annotated;
- ``layout``: furnishing and cluttering a room of any outline;
- ``look``: lights (count, colour temperature, intensity, ambient) and shading; ``sensor``:
  exposure, white balance, colour grading, noise, vignetting, motion blur, JPEG quality;
- ``scene``: one broad scene, through the shared ``synth.assemble``.
"""
