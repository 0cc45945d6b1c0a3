"""``gaussdet view OUT``: a browser viewer (viser) to query a processed scene."""

from gaussdet.viewer.app import GaussDetViewer, port_free

__all__ = ["GaussDetViewer", "port_free"]
