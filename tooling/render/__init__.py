"""Headless software rendering (numpy only; no bpy, GPU or display): an orthographic z-buffer
rasteriser with flat Lambert shading, a zlib/struct PNG writer and reader, a 5 x 7 bitmap
font and a contact-sheet compositor. Used by the demo's ``demo.png``."""
from .png import PNGError, decode_png, encode_png, read_png, write_png
from .raster import Framing, RenderError, frame_points, render_mesh, view_rotation
from .font import draw_text, text_mask, text_width
from .sheet import contact_sheet

__all__ = ["PNGError", "decode_png", "encode_png", "read_png", "write_png", "Framing",
           "RenderError", "frame_points", "render_mesh", "view_rotation", "draw_text",
           "text_mask", "text_width", "contact_sheet"]
