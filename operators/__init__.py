"""Operators of the add-on (thin: they call blender/ and the core)."""
from . import display, editing, jobs, markers, setups

classes = jobs.classes + markers.classes + display.classes + editing.classes + setups.classes
