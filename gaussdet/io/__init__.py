"""Readers and writers for the formats users already have: INRIA 3DGS PLY,
INRIA ``cameras.json``, COLMAP models, nerfstudio ``transforms.json``."""

from gaussdet.io.cameras import Camera, load_cameras
from gaussdet.io.gaussians import GaussianModel, read_ply, write_ply
from gaussdet.io.scene import Scene, load_scene

__all__ = ["Camera", "GaussianModel", "Scene", "load_cameras", "load_scene", "read_ply", "write_ply"]
