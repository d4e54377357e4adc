"""Similarity transforms x -> scale * rotation @ x + translation (mm): the template-to-camera pose of
the reconstruction and the prediction-to-ground-truth alignment of the evaluation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Similarity"]


@dataclass(frozen=True)
class Similarity:
    """x -> scale * rotation @ x + translation.

    Attributes
    ----------
    scale : float
    rotation : (3, 3) float64
        Proper rotation.
    translation : (3,) float64
        mm.
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Similarity:
        """From a 4x4 similarity matrix (uniform scale times a rotation, plus translation)."""
        m = np.asarray(matrix, dtype=np.float64)
        linear = m[:3, :3]
        scale = float(np.cbrt(np.linalg.det(linear)))
        return cls(scale, linear / scale, m[:3, 3].copy())

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation about its axis, degrees."""
        c = (np.trace(self.rotation) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n, 3)."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def compose(self, inner: Similarity) -> Similarity:
        """self after inner."""
        return Similarity(self.scale * inner.scale, self.rotation @ inner.rotation,
                          self.scale * self.rotation @ inner.translation + self.translation)

    def inverse(self) -> Similarity:
        """x -> (rotation' @ (x - translation)) / scale: undoes `apply`."""
        rotation_t = self.rotation.T
        return Similarity(1.0 / self.scale, rotation_t, -(rotation_t @ self.translation) / self.scale)

    def perturbed(self, x: np.ndarray) -> Similarity:
        """The transform moved by a local 7-vector, the parametrisation of the pose optimisers.

        Parameters
        ----------
        x : (7,) float
            Rotation vector (rad) applied after this rotation, translation added (mm), log of
            the scale factor.

        Returns
        -------
        Similarity
            ``Similarity(scale * exp(x[6]), R(x[:3]) @ rotation, translation + x[3:6])``.
        """
        x = np.asarray(x, dtype=np.float64)
        return Similarity(self.scale * float(np.exp(x[6])), _rotvec_matrix(x[:3]) @ self.rotation,
                          self.translation + x[3:6])


# The pose optimisers' finite-difference Jacobians perturb one parameter at a time, so most of their
# `perturbed` calls repeat a rotation vector: its matrix is kept (scipy's conversion costs about 50
# microseconds a call, most of a residual's time). The same floats as a fresh conversion.
_ROTVEC_CACHE: dict[bytes, np.ndarray] = {}
_ROTVEC_CACHE_SIZE = 64


def _rotvec_matrix(rotvec: np.ndarray) -> np.ndarray:
    """The (3, 3) rotation matrix of a rotation vector (scipy's), read-only, remembered."""
    from scipy.spatial.transform import Rotation

    key = np.ascontiguousarray(rotvec, dtype=np.float64).tobytes()
    matrix = _ROTVEC_CACHE.get(key)
    if matrix is None:
        matrix = Rotation.from_rotvec(rotvec).as_matrix()
        matrix.flags.writeable = False
        if len(_ROTVEC_CACHE) >= _ROTVEC_CACHE_SIZE:
            _ROTVEC_CACHE.clear()
        _ROTVEC_CACHE[key] = matrix
    return matrix
