"""Front-camera rendering (Pillow); imported only where a frame is wanted."""

from .camera import PinholeCamera
from .raster import FrontCamera

__all__ = ["FrontCamera", "PinholeCamera"]
