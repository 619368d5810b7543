"""Operators of the add-on (thin: they call blender/ and the core)."""
from . import display, editing, jobs, live, markers, setups

classes = (jobs.classes + markers.classes + display.classes + editing.classes + setups.classes
           + live.classes)
