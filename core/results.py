"""What localizing one query produces; shared by the localizers, the jobs and the evaluation."""
from __future__ import annotations

from dataclasses import dataclass, field

import pycolmap


@dataclass
class LocalizationResult:
    """Outcome for one query. `cam_from_world` is None when the query was not localized: it is
    then a failure (infinite error) in every evaluation, never some other image's pose.

    timings: seconds per stage, e.g. {"extract": .., "match": .., "pose": ..}.
    info: free-form diagnostics (e.g. retrieved database image for the heavy variant;
        "verification": the score, its cues and, for a refused pose, the pose itself).
    score: the pose's verification score in [0, 1] (`pipeline.verification`), also for a pose
        that verification refused; None when no pose was estimated or verification is off.
    """

    name: str
    cam_from_world: pycolmap.Rigid3d | None
    num_matches: int = 0
    num_inliers: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    variant: str = ""
    reason: str = ""  # why it failed, when it did
    info: dict = field(default_factory=dict)
    score: float | None = None

    @property
    def localized(self) -> bool:
        return self.cam_from_world is not None
