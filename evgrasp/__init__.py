"""evgrasp: from raw event-camera recordings to a trained grasping network."""

from evgrasp.errors import EvgraspError, FormatError

__version__ = "0.1.0"

__all__ = ["Events", "EvgraspError", "FormatError", "__version__"]


def __getattr__(name: str):
    # Events (and with it NumPy) is imported on first use, so that the ``evgrasp`` command
    # can set up NumPy's environment before NumPy loads (see evgrasp.cli.main)
    if name == "Events":
        from evgrasp.events import Events

        globals()["Events"] = Events
        return Events
    raise AttributeError(f"module 'evgrasp' has no attribute {name!r}")
