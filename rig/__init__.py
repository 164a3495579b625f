"""cartrig: design, simulate and run the SMC-via-ALQR controller of a two-cart spring rig."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cartrig")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
