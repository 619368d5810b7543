"""File I/O without bpy: OBJ meshes (vertex order preserved), marker-pair files, PC2
point caches.  All errors are ``FileFormatError`` (a ``ValueError``) with a one-line
message; ``MissingFileError`` (also a ``FileNotFoundError``) for missing inputs."""
from ._common import FileFormatError, MissingFileError, atomic_write
from .markers import check_markers, parse_markers, read_markers, write_markers
from .obj import (ObjMesh, normalize_polygons, obj_faces_text, read_obj, read_obj_pose,
                  triangulate_fan, write_obj)
from .pc2 import Pc2Header, Pc2Writer, join_pc2, pc2_header, read_pc2, read_pc2_header, write_pc2

__all__ = [
    "FileFormatError", "MissingFileError", "atomic_write",
    "read_markers", "parse_markers", "write_markers", "check_markers",
    "ObjMesh", "read_obj", "read_obj_pose", "write_obj", "obj_faces_text", "triangulate_fan", "normalize_polygons",
    "Pc2Header", "read_pc2", "read_pc2_header", "write_pc2", "join_pc2", "pc2_header", "Pc2Writer",
]
