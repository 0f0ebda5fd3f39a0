"""What localizing one query produces; shared by the localizers, the jobs and the evaluation."""
from __future__ import annotations

from dataclasses import dataclass, field

import pycolmap


@dataclass
class LocalizationResult:
    """Outcome for one query. `cam_from_world` is None when the query was not localized: it is
    then a failure (infinite error) in every evaluation, never some other image's pose.

    timings: seconds per stage, e.g. {"extract": .., "match": .., "pose": ..}.
    info: free-form diagnostics (e.g. retrieved database image for the heavy variant).
    """

    name: str
    cam_from_world: pycolmap.Rigid3d | None
    num_matches: int = 0
    num_inliers: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    variant: str = ""
    reason: str = ""  # why it failed, when it did
    info: dict = field(default_factory=dict)

    @property
    def localized(self) -> bool:
        return self.cam_from_world is not None
