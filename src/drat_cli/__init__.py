"""drat: sample-transfer meta-RL (DRaT and its baselines) as a CLI and a library."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("drat-cli")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"
