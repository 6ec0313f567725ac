"""Rigid objects: GRAB's 51-object catalog, user meshes, and marker layouts.

    >>> from grabdata.objects import get_object, list_objects, load_mesh, export
    >>> mug = get_object("mug")          # ObjectModel, metres, z = 0 the table
    >>> mug.markers.shape                # (K, 3) marker centres on the surface
    (8, 3)
    >>> cup = load_mesh("my_cup.ply", scale=0.001)   # a user mesh in mm

See :mod:`grabdata.objects.catalog` for sizes and the frame convention.
"""

from grabdata.objects.catalog import clear_cache, get_object, list_objects
from grabdata.objects.markers import MARKER_RADIUS, place_markers
from grabdata.objects.mesh import MeshError, ObjectModel, export, load_mesh

__all__ = [
    "MARKER_RADIUS",
    "MeshError",
    "ObjectModel",
    "clear_cache",
    "export",
    "get_object",
    "list_objects",
    "load_mesh",
    "place_markers",
]
