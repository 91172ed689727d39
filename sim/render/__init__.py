"""Front-camera rendering (Pillow); imported only where a frame is wanted."""

from .camera import PinholeCamera
from .environment import LIGHTS, SCENES, WEATHERS, Environment
from .raster import FrontCamera

__all__ = ["LIGHTS", "SCENES", "WEATHERS", "Environment", "FrontCamera", "PinholeCamera"]
