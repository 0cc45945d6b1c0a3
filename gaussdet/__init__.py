"""GaussDet: open-vocabulary and referring segmentation of 3D Gaussian Splatting
scenes by lifting 2D detections onto 3D instance groups (VASD)."""

__version__ = "0.1.0"

from gaussdet.errors import GaussDetError  # noqa: E402

__all__ = ["GaussDetError", "__version__"]
