"""evgrasp: from raw event-camera recordings to a trained grasping network."""

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events

__version__ = "0.1.0"

__all__ = ["Events", "EvgraspError", "FormatError", "__version__"]
