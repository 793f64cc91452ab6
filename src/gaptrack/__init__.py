"""gaptrack: multi-camera BEEtag motion capture and gap-traversal analysis."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gaptrack")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
