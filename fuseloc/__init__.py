"""FuseLoc: structure-based localization with fused local and global descriptors."""
__version__ = "0.1.0"
