"""Tooling shipped with the add-on but not part of its core: :mod:`.procedural` (procedural
creatures and primitives: the test and demo data) and :mod:`.render` (a small numpy PNG renderer
for contact sheets).  No bpy; they import nothing else of the package."""
