"""The versioned, chunked Zarr codebook store: `CodebookStore` (see store.py and
docs/codebook-format.md)."""
from .layout import (
    DEFAULT_CHUNK_POINTS,
    CodebookStoreError,
    CorruptChunkError,
    CorruptVersionError,
    EmptyStoreError,
    IncompleteVersionError,
    MisalignedRangeError,
    StagingNotFound,
    VersionNotFound,
)
from .reader import CodebookReader, PointRange, VerifiedArray
from .store import CodebookStore, export_codebook, import_codebook
from .writer import VersionWriter, finalise_means

__all__ = ["CodebookStore", "import_codebook", "export_codebook", "CodebookReader", "VersionWriter", "PointRange", "VerifiedArray",
           "finalise_means",
           "DEFAULT_CHUNK_POINTS", "CodebookStoreError", "VersionNotFound", "EmptyStoreError", "StagingNotFound",
           "MisalignedRangeError", "IncompleteVersionError", "CorruptVersionError", "CorruptChunkError"]
