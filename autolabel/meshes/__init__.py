"""Rigid distal-phalanx meshes: built-in procedural thumb/index, any trimesh file, MANO import.

Every loader returns a :class:`Mesh` (and :class:`MeshArrays` holds one as device arrays):
a closed triangle mesh in millimetres, wound counter-clockwise seen from outside (signed
volume > 0), with the index of its tip vertex (the point farthest along the phalanx axis)
and its length.

Built-in mesh frame, stated once: origin at the centre of the DIP-joint end, ``+x`` along
the phalanx toward the tip, ``+y`` toward the nail (dorsal), ``+z = x × y``. :func:`builtin`
and :func:`load_mano` return meshes in this frame; :func:`load_mesh` keeps a file's own
coordinates. Imports nothing else of ``autolabel`` but its errors.

Examples
--------
>>> from autolabel.meshes import builtin
>>> mesh = builtin("thumb")
>>> mesh.length_mm, len(mesh.faces)
(23.5, 260)
"""

from ..errors import MeshError
from ._builtin import PhalanxShape, builtin
from ._load import load_mesh
from ._mano import load_mano
from ._mesh import Mesh, MeshArrays

__all__ = ["Mesh", "MeshArrays", "MeshError", "PhalanxShape", "builtin", "load_mano", "load_mesh"]
