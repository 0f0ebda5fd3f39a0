"""Training a place descriptor's head on the map's own database images, with the known poses as
supervision (docs/place-descriptor.md).

The map builder knows every database pose. Two database images show the same place when their
cameras are close and look the same way, or when they observe enough of the same map points;
they show different places when they are far apart and share no points. The city's repeated
facade designs put look-alike images among the different places, so the hard negatives come
for free. Several augmented views of each database image (generic photometric changes: exposure,
gamma, colour cast, noise, blur, low light; and crops, scales and small rotations) give more views
per place; the frozen trunk describes each view once, and the small head trains on those cached
feature maps.

Nothing here uses the scene renderer: the augmentations are generic image operations, so a
benchmark on rendered conditions measures the method, not a copy of the renderer.
"""
from __future__ import annotations

import json
import logging
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from ...core.errors import ConfigError, ShapeError
from ...core.shapes import check_shape

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- supervision


@dataclass(frozen=True)
class DatabaseViews:
    """The known poses of the database images a head is trained on.

    centres `[M x 3]` camera centres, axes `[M x 3]` unit viewing directions (camera z in the
    world), points: per image the map point ids it observes (int64 arrays; None where the model
    has no points, e.g. a rendered scene before triangulation).
    """

    centres: np.ndarray
    axes: np.ndarray
    points: tuple[np.ndarray, ...] | None = None

    def __post_init__(self):
        check_shape("database centres", self.centres, (None, 3))
        check_shape("database viewing directions", self.axes, (len(self.centres), 3))
        if self.points is not None and len(self.points) != len(self.centres):
            raise ShapeError(f"database views: {len(self.points)} point lists for {len(self.centres)} cameras")

    def __len__(self) -> int:
        return len(self.centres)

    @classmethod
    def from_reconstruction(cls, reconstruction, names: Sequence[str]) -> "DatabaseViews":
        """The poses (and observed points) of `names` in a pycolmap.Reconstruction."""
        from ...core.geometry import camera_center

        by_name = {img.name: img for img in reconstruction.images.values()}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise ShapeError(f"{len(missing)} database image(s) are not in the model, e.g. {missing[:3]}")
        centres, axes, points = [], [], []
        for n in names:
            img = by_name[n]
            pose = img.cam_from_world()
            centres.append(camera_center(pose))
            axes.append(pose.rotation.matrix()[2])
            points.append(np.array([p.point3D_id for p in img.points2D if p.has_point3D()], dtype=np.int64))
        has_points = any(len(p) for p in points)
        return cls(np.array(centres, dtype=np.float64), np.array(axes, dtype=np.float64),
                   tuple(points) if has_points else None)


@dataclass(frozen=True)
class PlaceTrainingConfig:
    """How the head is trained (defaults: the configuration measured on city-small, docs/place-descriptor.md).

    positive_m / positive_deg: two cameras closer than this, looking within this angle, show the
    same place (the retrieval benchmark's own rule is 10 m / 45 deg); positive_covisible: or they
    share at least this share of the smaller one's map points. negative_m: cameras farther apart
    than this (and sharing no points) show different places; in between a pair is left out.
    views: augmented views per database image (the original is view 0); steps, batch_size (places
    per step), lr, weight_decay, temperature of the contrastive loss; threads: torch's threads
    (1: on a shared 2-core machine a second thread mostly spins, tests/conftest.py).
    """

    positive_m: float = 10.5
    positive_deg: float = 45.0
    positive_covisible: float = 0.3
    negative_m: float = 25.0
    views: int = 4
    steps: int = 300
    batch_size: int = 32
    lr: float = 1e-2
    weight_decay: float = 1e-4
    temperature: float = 0.1
    threads: int = 1

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def place_pairs(views: DatabaseViews, config: PlaceTrainingConfig = PlaceTrainingConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(positive `[M x M]` bool, negative `[M x M]` bool): which database pairs show the same
    place and which certainly do not (the diagonal is positive: an image and its augmented views).

    Raises ShapeError when no image has a positive other than itself: a database whose cameras
    never overlap gives no supervision."""
    c, a = views.centres, views.axes
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    angle = np.degrees(np.arccos(np.clip(a @ a.T, -1.0, 1.0)))
    pos = (dist <= config.positive_m) & (angle < config.positive_deg)
    shared = np.zeros_like(pos)
    if views.points is not None:
        sets = [np.unique(p) for p in views.points]
        for i in range(len(sets)):
            for j in range(i + 1, len(sets)):
                n = np.intersect1d(sets[i], sets[j], assume_unique=True).size
                smaller = max(1, min(len(sets[i]), len(sets[j])))
                shared[i, j] = shared[j, i] = n > 0
                if n / smaller >= config.positive_covisible:
                    pos[i, j] = pos[j, i] = True
    np.fill_diagonal(pos, True)
    neg = (dist > config.negative_m) & ~shared & ~pos
    if len(views) < 2 or not (pos.sum(1) > 1).any():
        raise ShapeError(f"place descriptor training: none of the {len(views)} database images has a positive "
                         f"(another camera within {config.positive_m:g} m and {config.positive_deg:g} deg, or "
                         f"sharing {config.positive_covisible:.0%} of its map points): nothing to learn from")
    if not neg.any():
        raise ShapeError(f"place descriptor training: no two database images are more than {config.negative_m:g} m "
                         "apart: no negatives to learn from")
    return pos, neg


# ----------------------------------------------------------------------------- augmentation


def augment(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`[H x W x 3]` uint8 -> one random generic view of it, same size, uint8.

    Geometry: a crop of 55-100 % of each side at a random place, a rotation of up to 6 deg,
    resized back (more views per place: the query is never exactly where a database camera was).
    Photometry, each with some probability: exposure (x 2^-3 .. 2^1), gamma (0.6 .. 1.8), colour
    cast (per-channel gains 0.8 .. 1.2), low light (x 0.03 .. 0.25 with a lifted black level and
    strong noise), blur (Gaussian, radius up to 3 px), sensor noise.
    """
    from PIL import Image, ImageFilter

    h, w = image.shape[:2]
    im = Image.fromarray(image)
    s = rng.uniform(0.55, 1.0)
    cw, ch = int(round(w * s)), int(round(h * rng.uniform(max(0.55, s - 0.15), min(1.0, s + 0.15))))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    im = im.crop((x0, y0, x0 + cw, y0 + ch))
    if rng.random() < 0.5:
        im = im.rotate(float(rng.uniform(-6, 6)), resample=Image.Resampling.BILINEAR)
    im = im.resize((w, h), Image.Resampling.BILINEAR)
    if rng.random() < 0.3:
        im = im.filter(ImageFilter.GaussianBlur(float(rng.uniform(0.5, 3.0))))
    x = np.asarray(im, dtype=np.float32) / 255.0
    if rng.random() < 0.7:
        x = x * 2.0 ** rng.uniform(-3.0, 1.0)
    if rng.random() < 0.5:
        x = np.clip(x, 0, 1) ** rng.uniform(0.6, 1.8)
    if rng.random() < 0.5:
        x = x * rng.uniform(0.8, 1.2, size=3).astype(np.float32)
    if rng.random() < 0.25:  # low light: little signal, a lifted black level, strong noise
        x = x * rng.uniform(0.03, 0.25) + rng.uniform(0.0, 0.04)
        x = x + rng.normal(0.0, rng.uniform(0.01, 0.04), x.shape).astype(np.float32)
    if rng.random() < 0.4:
        x = x + rng.normal(0.0, rng.uniform(0.005, 0.05), x.shape).astype(np.float32)
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)


# ----------------------------------------------------------------------------- training


@contextmanager
def deterministic(seed: int, threads: int):
    """Deterministic CPU training inside the block: fixed threads, torch's deterministic
    algorithms, torch's global generator seeded; the caller's settings come back afterwards."""
    import torch

    before = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        torch.use_deterministic_algorithms(before[1])


def contrastive_loss(desc, place, pos, neg, temperature: float):
    """Supervised contrastive loss over a batch of descriptors `[B x G]` (unit norm) of database
    images `place` `[B]`: each row's positives (same place by `pos`) against its negatives
    (`neg`); pairs in neither are left out."""
    import torch

    sim = desc @ desc.T / temperature
    p = pos[place][:, place].clone()
    n = neg[place][:, place]
    p.fill_diagonal_(False)
    valid = p.any(1)
    logits = sim.masked_fill(~(p | n), float("-inf"))
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    per_row = -(log_prob.masked_fill(~p, 0.0).sum(1) / p.sum(1).clamp(min=1))
    return per_row[valid].mean()


def train_head(head, features, pos: np.ndarray, neg: np.ndarray, config: PlaceTrainingConfig, seed: int) -> dict:
    """Train `head` (a torch module `[B x C x h x w]` -> `[B x G]` unit norm) in place on cached
    trunk features `[M x V x C x h x w]` (V views of each of M database images).

    Each step draws `batch_size` places, half of them chosen near an already drawn one (so the
    batch holds positives and the hardest negatives: neighbours just beyond the positive radius
    and look-alike designs), and one random view of each image twice. Returns training
    statistics (loss at start and end, seconds)."""
    import torch

    m, v = features.shape[:2]
    if len(pos) != m:
        raise ShapeError(f"place descriptor training: {len(pos)} poses for {m} database images")
    g = torch.Generator().manual_seed(seed)
    pos_t, neg_t = torch.from_numpy(pos), torch.from_numpy(neg)
    has_pos = [torch.nonzero(pos_t[i] & (torch.arange(m) != i)).flatten() for i in range(m)]
    opt = torch.optim.AdamW([p for p in head.parameters() if p.requires_grad], lr=config.lr,
                            weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=config.steps, pct_start=0.1)
    b = min(config.batch_size, m)
    losses, t0 = [], time.perf_counter()
    head.train()
    for step in range(config.steps):
        anchors = torch.randperm(m, generator=g)[: (b + 1) // 2]
        partners = []
        for i in anchors.tolist():  # a positive of each anchor where it has one, else any image
            cand = has_pos[i]
            partners.append(int(cand[torch.randint(len(cand), (1,), generator=g)]) if len(cand) else i)
        place = torch.cat([anchors, torch.tensor(partners)])[:b]
        view = torch.randint(v, (len(place),), generator=g)
        view2 = torch.randint(v, (len(place),), generator=g)
        x = torch.cat([features[place, view], features[place, view2]]).float()
        desc = head(x)
        loss = contrastive_loss(desc, torch.cat([place, place]), pos_t, neg_t, config.temperature)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == config.steps - 1:
            logger.info("place head step %d/%d loss %.3f", step + 1, config.steps, losses[-1])
    head.eval()
    k = max(1, min(20, len(losses) // 5))
    return {"loss_start": float(np.mean(losses[:k])), "loss_end": float(np.mean(losses[-k:])),
            "seconds": time.perf_counter() - t0, "steps": config.steps}


def check_training_input(num_images: int, num_poses: int) -> None:
    """Refuse a training set whose images and poses do not pair up, or that is too small."""
    if num_images != num_poses:
        raise ShapeError(f"place descriptor training: {num_images} database images but {num_poses} poses")
    if num_images < 2:
        raise ConfigError(f"place descriptor training needs at least 2 database images, got {num_images}")
