"""Where a direct (codebook) localizer loses a query: one cause per query that misses
(0.25 m, 2 deg), in the order the pipeline runs.

1. `retrieval` (heavy only): the retrieved database image is not within 10 m / 45 deg of the
   query's true pose (bench/oracle_retrieval.py's `pose_close`), so the global part it fuses in
   belongs to another place;
2. `matches`: fewer than `MIN_CORRECT` of the query's 1-NN codebook matches are correct (their
   3D point projects within `CORRECT_PX` of the keypoint under the true pose, as
   bench/aliasing.py counts them): no PnP can recover the pose;
3. `pnp`: enough correct matches, but RANSAC returned no pose or a wrong one (before
   verification: the pose the score was given to, `evaluation.scored_pose`);
4. `verification`: RANSAC's pose was within (0.25 m, 2 deg) and verification refused it.

The 1-NN matches are recomputed exactly as the localizer makes them (`Localizer.fuse_query`,
then its own index), before the covisibility vote: the vote can only remove matches.
"""
from __future__ import annotations

from collections import Counter
from typing import Mapping, Sequence

import numpy as np

from fuseloc.core.geometry import pose_error, project

CAUSES = ("retrieval", "matches", "pnp", "verification")
CORRECT_PX = 8.0  # the benchmark's PnP inlier threshold
MIN_CORRECT = 12  # PoseConfig.min_inliers: fewer correct matches cannot give an accepted pose


def correct_matches(localizer, local, global_desc, camera, name, cam_from_world) -> int:
    """How many of the query's 1-NN codebook matches are right under its true pose."""
    if not len(local):
        return 0
    fused = localizer.fuse_query(local, global_desc, camera, name).fused
    if fused is None:
        return 0
    fused = fused[: len(local)]  # the first candidate's block (heavy fuses the nearest image first)
    _, ids = localizer.index.search(fused, 1)
    nn = ids[:, 0]
    ok = nn >= 0
    pix, _ = project(camera, cam_from_world, localizer.codebook.xyz[nn[ok]])
    with np.errstate(invalid="ignore"):  # NaN: behind the camera
        return int(np.sum(np.linalg.norm(pix - local.keypoints[ok], axis=1) <= CORRECT_PX))


def within(pose, truth, threshold=(0.25, 2.0)) -> bool:
    if pose is None:
        return False
    dt, dr = pose_error(pose, truth)
    return bool(dt <= threshold[0] and dr <= threshold[1])


def diagnose(records: Sequence, ground_truth: Mapping, localizer, local: Mapping, globals_: Mapping,
             cameras: Mapping, retrieval_ok: Mapping[str, bool] | None = None) -> dict[str, str]:
    """{query name: cause} for every record whose pose misses (0.25 m, 2 deg) ("" for the
    others). `retrieval_ok`: heavy's per-query retrieval verdict (None: not a retrieval method).
    `globals_`: the global descriptor the localizer was given per query (the oracle's for
    heavy-oracle)."""
    from fuseloc.pipeline.evaluation import scored_pose

    out = {}
    for r in records:
        truth = ground_truth[r.name]
        if within(r.cam_from_world, truth):
            out[r.name] = ""
        elif retrieval_ok is not None and not retrieval_ok[r.name]:
            out[r.name] = "retrieval"
        elif correct_matches(localizer, local[r.name], globals_[r.name], cameras[r.name], r.name, truth) < MIN_CORRECT:
            out[r.name] = "matches"
        elif within(scored_pose(r), truth) and r.cam_from_world is None:
            out[r.name] = "verification"
        else:
            out[r.name] = "pnp"
    return out


def tally(causes: Mapping[str, str], condition_of) -> dict[str, Counter]:
    """{condition or "all": Counter of causes (and "ok")} from `diagnose`'s output."""
    out: dict[str, Counter] = {"all": Counter()}
    for name, cause in causes.items():
        key = cause or "ok"
        out["all"][key] += 1
        out.setdefault(condition_of(name), Counter())[key] += 1
    return out
