"""Parts of the distributed map build (jobs/build_map.py): configuration, spill folder, reduce,
image encoding actors, observation sources."""
from .config import BUILD_PRESETS, BuildConfig, build_preset
from .synthetic import ObservationSource, SyntheticObservations

__all__ = ["BUILD_PRESETS", "BuildConfig", "build_preset", "ObservationSource", "SyntheticObservations"]
