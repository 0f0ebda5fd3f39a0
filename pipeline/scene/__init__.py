"""The embedded default scene: a procedural city rendered on the CPU, with facade designs reused
at distant places (perceptual aliasing), a few unique landmarks, a database drive and query poses
under changed conditions. `make_scene(out_dir, preset, seed)` writes a dataset in the standard
layout; see `make.py`."""
from .layout import CityLayout, load_layout
from .make import depth_path, make_scene, read_depth
from .presets import PRESETS, ScenePreset, get_preset
from .render import CONDITIONS, Condition, get_condition

__all__ = [
    "CONDITIONS", "CityLayout", "Condition", "PRESETS", "ScenePreset", "depth_path", "get_condition",
    "get_preset", "load_layout", "make_scene", "read_depth",
]
