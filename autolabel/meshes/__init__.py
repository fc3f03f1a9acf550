"""Rigid distal-phalanx meshes: built-in procedural thumb/index, any trimesh file, MANO import.

Every loader returns a :class:`Mesh`: a closed triangle mesh in millimetres, wound
counter-clockwise seen from outside (signed volume > 0), with the index of its tip vertex
(the point farthest along the phalanx axis) and its length.

Built-in mesh frame, stated once: origin at the centre of the DIP-joint end, ``+x`` along
the phalanx toward the tip, ``+y`` toward the nail (dorsal), ``+z = x × y``. :func:`builtin`
and :func:`load_mano` return meshes in this frame; :func:`load_mesh` keeps a file's own
coordinates. Imports nothing else of ``autolabel``.

Example:
    >>> from autolabel.meshes import builtin
    >>> mesh = builtin("thumb")
    >>> mesh.length_mm, len(mesh.faces)
    (23.5, 260)
"""

from ._builtin import DEFAULT_FACES, DIGITS, SHAPES, PhalanxShape, builtin
from ._load import MeshError, boundary_edge_counts, load_mesh, principal_tip
from ._mano import MANO_JOINTS, MANO_TIPS, load_mano, read_mano_pickle
from ._mesh import Mesh

__all__ = [
    "Mesh", "MeshError",
    "builtin", "DIGITS", "SHAPES", "PhalanxShape", "DEFAULT_FACES",
    "load_mesh", "boundary_edge_counts", "principal_tip",
    "load_mano", "read_mano_pickle", "MANO_JOINTS", "MANO_TIPS",
]
