"""cellrt: the runtime of a robotic English-wheel sheet-forming cell with an adaptive digital twin."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cellrt")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"
