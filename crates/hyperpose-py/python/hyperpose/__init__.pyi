"""Type stubs of the hyperpose package (the compiled module hyperpose._hyperpose)."""

import os
from typing import Any, Literal, Sequence, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

ArrayLike = npt.ArrayLike
FloatArray = npt.NDArray[np.floating[Any]]
DType = Union[str, type, np.dtype[Any], None]
ImagePath = Union[str, "os.PathLike[str]"]
Images = Union[npt.NDArray[np.uint8], ImagePath, Sequence[Union[npt.NDArray[np.uint8], ImagePath]]]
Annotations = Union[ArrayLike, Sequence[ArrayLike]]

def grid(level: int, dtype: DType = ...) -> FloatArray:
    """The Hopf grid of `level` (0 to 6): [72·8^level, 3, 3], index for index IPDF's grid."""

def grid_size(level: int) -> int:
    """Number of rotations of the grid of `level`: 72·8^level."""

@overload
def nearest(rotations: ArrayLike, level: int, return_distance: Literal[False] = ...) -> npt.NDArray[np.int64]: ...
@overload
def nearest(
    rotations: ArrayLike, level: int, return_distance: Literal[True]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]: ...

def geodesic_distance(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Angle in radians between rotations [..., 3, 3] (equal shapes, or one single [3, 3])."""

@overload
def min_geodesic_distance(rotations: ArrayLike, set: ArrayLike, return_index: Literal[False] = ...) -> FloatArray: ...
@overload
def min_geodesic_distance(
    rotations: ArrayLike, set: ArrayLike, return_index: Literal[True]
) -> tuple[FloatArray, npt.NDArray[np.int64]]: ...
def matrix_to_quaternion(rotations: ArrayLike) -> FloatArray:
    """Unit quaternions [..., 4] in (w, x, y, z) order, w ≥ 0."""

def quaternion_to_matrix(quaternions: ArrayLike) -> FloatArray:
    """Rotation matrices [..., 3, 3] of quaternions [..., 4] (w, x, y, z), normalised here."""

def matrix_to_axis_angle(rotations: ArrayLike) -> FloatArray:
    """Axis-angle vectors [..., 3] (unit axis times angle, angle in [0, π])."""

def axis_angle_to_matrix(vectors: ArrayLike) -> FloatArray:
    """Rotation matrices [..., 3, 3] of axis-angle vectors [..., 3]."""

def euler_to_matrix(angles: ArrayLike, order: str, degrees: bool = ...) -> FloatArray:
    """Euler angles [..., 3] to matrices; "ZYX" intrinsic, "zyx" extrinsic (SciPy's reading)."""

def matrix_to_euler(rotations: ArrayLike, order: str, degrees: bool = ...) -> FloatArray:
    """Matrices to Euler angles [..., 3] in `order` (as for euler_to_matrix)."""

def random_rotations(n: int, seed: int = ..., dtype: DType = ...) -> FloatArray:
    """`n` uniform (Haar) rotations [n, 3, 3] from a seeded ChaCha8 generator."""

def symmetry_group(name: str, steps: int = ...) -> npt.NDArray[np.float64]:
    """A SYMSOL solid's symmetry rotations [K, 3, 3] (tet, cube, icosa, cone, cyl, tetX, cylO, sphereX)."""

def symmetry_of_mesh(
    vertices: ArrayLike, faces: ArrayLike, colors: Union[ArrayLike, None] = ..., tolerance: float = ...
) -> npt.NDArray[np.float64]:
    """A mesh's proper rotation symmetries [K, 3, 3] about its area centroid, identity first (`render --symmetry auto`)."""

def embed(
    rotations: ArrayLike,
    kind: Literal["positional", "gaussian", "wigner", "identity"] = ...,
    frequencies: int = ...,
    form: Literal["paper", "ipdf"] = ...,
    features: int = ...,
    sigma: float = ...,
    seed: int = ...,
    max_degree: int = ...,
) -> npt.NDArray[np.float32]:
    """The model's rotation embeddings, float32 [..., D]."""

def log_likelihood(log_density: ArrayLike, annotations: Annotations) -> Union[float, npt.NDArray[np.float64]]:
    """Log likelihood of the annotations at their nearest grid points (volume π²), per image."""

def spread_deg(log_density: ArrayLike, annotations: Annotations) -> Union[float, npt.NDArray[np.float64]]:
    """Expected distance in degrees of the density to the nearest annotation, per image."""

def errors_deg(log_density: ArrayLike, annotations: Annotations) -> Union[float, npt.NDArray[np.float64]]:
    """Error in degrees of each density's grid argmax against the nearest annotation."""

def acc_at(log_density: ArrayLike, annotations: Annotations, deg: float) -> float:
    """Fraction of images whose grid argmax is within `deg` degrees of an annotation."""

def median_error_deg(log_density: ArrayLike, annotations: Annotations) -> float:
    """Median over images of the grid argmax's error in degrees."""

def evaluate(log_density: ArrayLike, annotations: Annotations) -> dict[str, Any]:
    """All metrics as one class of `hyperpose eval --likelihood nearest-grid`, plus per-image arrays."""

class Model:
    """A trained HyperPose run (the --out folder of `hyperpose train`)."""

    @staticmethod
    def load(run_dir: Union[str, "os.PathLike[str]"], device: str = ...) -> "Model":
        """Loads a run onto "cpu" or "cuda"; FileNotFoundError if the folder or its files are missing."""
    @property
    def image_size(self) -> int: ...
    @property
    def run_dir(self) -> str: ...
    @property
    def config(self) -> dict[str, Any]: ...
    def predict(
        self, images: Images, level: int = ..., bbox: ArrayLike | None = ..., turned_views: int = ...
    ) -> npt.NDArray[np.float32]:
        """Log densities over the grid of `level`: [N] for one image, [B, N] for a batch."""
    def log_density(
        self,
        images: Images,
        rotations: ArrayLike,
        level: int = ...,
        bbox: ArrayLike | None = ...,
        turned_views: int = ...,
    ) -> npt.NDArray[np.float32]:
        """Log densities at `rotations` [M, 3, 3], normalised over the grid of `level`."""
    def modes(
        self,
        images: Images,
        k: int = ...,
        level: int = ...,
        min_separation_deg: float = ...,
        bbox: ArrayLike | None = ...,
    ) -> Union[dict[str, npt.NDArray[Any]], list[dict[str, npt.NDArray[Any]]]]:
        """The k most probable separated grid cells: rotations, log_density, probability, index."""
