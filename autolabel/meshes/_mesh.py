"""The rigid phalanx mesh type shared by every loader, and its device arrays."""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

__all__ = ["Mesh", "MeshArrays"]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A closed triangle mesh of a distal phalanx, in its own frame, in millimetres.

    Attributes
    ----------
    vertices : ``(V, 3)`` float32 positions in the mesh frame (mm).
    faces : ``(F, 3)`` int32 vertex indices, wound counter-clockwise seen from outside.
    tip_index : index of the tip vertex: the point farthest along the phalanx axis.
    length_mm : phalanx length along its axis (DIP joint to tip), mm.
    name : a short label (``"index"``, ``"thumb"``, a file name, ...).

    Built-in mesh frame: origin at the centre of the DIP-joint end, ``+x`` along the phalanx
    toward the tip, ``+y`` toward the nail (dorsal), ``+z = x × y``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    tip_index: int
    length_mm: float
    name: str = "mesh"

    @property
    def tip(self) -> np.ndarray:
        """The tip vertex ``(3,)`` in the mesh frame."""
        return self.vertices[self.tip_index]

    def scaled(self, factor: float) -> Mesh:
        """Return the mesh uniformly scaled about its frame origin."""
        return Mesh(
            (self.vertices * np.float32(factor)).astype(np.float32), self.faces, self.tip_index,
            float(self.length_mm * factor), self.name,
        )


class MeshArrays(eqx.Module):
    """A :class:`Mesh` as device arrays, for the renderer and the fit (a pytree).

    Attributes
    ----------
    vertices : ``(V, 3)`` float32, mm, mesh frame.
    faces : ``(F, 3)`` int32.
    tip : ``(3,)`` float32, the tip vertex.
    """

    vertices: Float[Array, "V 3"]
    faces: Int[Array, "F 3"]
    tip: Float[Array, " 3"]

    @staticmethod
    def from_mesh(mesh: Mesh) -> MeshArrays:
        """Copy ``mesh`` to device arrays."""
        return MeshArrays(
            jnp.asarray(mesh.vertices, jnp.float32), jnp.asarray(mesh.faces, jnp.int32),
            jnp.asarray(mesh.tip, jnp.float32),
        )
