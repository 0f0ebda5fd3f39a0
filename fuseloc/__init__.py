"""FuseLoc: structure-based localization with fused local and global descriptors."""
# The one place the version is written: pyproject.toml reads it (setuptools dynamic version),
# `fuseloc --version` prints it, codebook versions record it.
__version__ = "0.1.0"
