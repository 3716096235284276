"""Weakrect shards as a PyTorch dataset of (image0, image1, K, R) training samples, with augmentation.

Sampling is a pure function of a *stream position*: position p is item ``perm_e[p mod n]`` of epoch
``e = p // n`` (``perm_e`` a permutation seeded by (seed, e)), augmented with a generator seeded by
(seed, p). A loader feeds positions ``range(step * batch, steps * batch)``, so any number of workers,
fork or spawn, and a resumed run all see exactly the same samples.

HDF5 files are opened lazily by the process that reads them and reopened after a fork; a dataset
pickled for spawn carries no handles (``weakrect.dataset.api.PairReader`` reads the pairs). The
train/validation split is in ``weakrect.dataset.split``. :class:`PairDataset` is also the public
``weakrect.PairDataset``: with a plain DataLoader, positions are ``0 .. len - 1`` of the epoch set
by :meth:`PairDataset.set_epoch`.

Samples are normalised as SC-Depth's data pipelines do it (``Normalize(mean=0.45, std=0.225)`` after
``ArrayToTensor``): every network and every loss sees ``(x - 0.45) / 0.225`` of the [0, 1] image.
Anything else that feeds a trained network (evaluation, inference) must call :func:`normalize`.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..dataset.api import PairReader
from ..dataset.reader import PairRef, list_pairs
from ..errors import InputError
from ..hardware import usable_cores
from .geometry import scale_intrinsics

#: SC-Depth's input normalisation (SC-SfMLearner ``train.py``, sc_depth_pl ``SC_Depth*.py``), per channel.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225


def normalize(images: torch.Tensor) -> torch.Tensor:
    """``(images - 0.45) / 0.225``: (..., 3, H, W) RGB in [0, 1] -> what the networks and losses see
    (values in [-2, 2.44]). A new tensor; the input is left as it is."""
    return (images - IMAGE_MEAN) / IMAGE_STD


def denormalize(images: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`normalize` (for display): normalised images -> RGB in [0, 1]."""
    return images * IMAGE_STD + IMAGE_MEAN


# --- augmentation (numpy, float32 H x W x 3 images in [0, 1]; K is 3 x 3 of those images) ---------


def resize(images: Sequence[np.ndarray], K: np.ndarray, width: int, height: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Resize every image to (width, height) and scale K to match."""
    h, w = images[0].shape[:2]
    if (w, h) == (width, height):
        return list(images), np.asarray(K, dtype=np.float64)
    interp = cv2.INTER_AREA if width < w and height < h else cv2.INTER_LINEAR
    out = [cv2.resize(im, (width, height), interpolation=interp) for im in images]
    return out, scale_intrinsics(K, width / w, height / h)


#: M = diag(-1, 1, 1), the mirror x -> -x of every camera that a horizontal flip is (``flip_horizontal``).
MIRROR = np.diag([-1.0, 1.0, 1.0])


def flip_horizontal(images: Sequence[np.ndarray], K: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Mirror the images left-right. The result is the image of the mirrored scene (x -> -x in every
    camera) through ``K' = F @ K @ diag(-1, 1, 1)``, F mapping u to ``w - 1 - u``: cx' = w - 1 - cx and
    the skew changes sign. Relative poses mirror as ``M R M``, ``M t`` (M = diag(-1, 1, 1))."""
    w = images[0].shape[1]
    F_ = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return [np.ascontiguousarray(im[:, ::-1]) for im in images], F_ @ K @ MIRROR


def scale_and_crop(
    images: Sequence[np.ndarray],
    K: np.ndarray,
    scale: float | tuple[float, float],
    x0_frac: float,
    y0_frac: float,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Zoom in by ``scale`` >= 1 (one factor, or ``(x, y)`` factors apart, as the references'
    RandomScaleCrop draws them) and crop back to the original size at the offset given as fractions
    of the slack; K is scaled and shifted by the crop."""
    h, w = images[0].shape[:2]
    sx, sy = (scale, scale) if np.isscalar(scale) else scale
    sw, sh = max(w, int(round(w * sx))), max(h, int(round(h * sy)))
    x0, y0 = int(round(x0_frac * (sw - w))), int(round(y0_frac * (sh - h)))
    out = [cv2.resize(im, (sw, sh), interpolation=cv2.INTER_LINEAR)[y0 : y0 + h, x0 : x0 + w] for im in images]
    K = scale_intrinsics(K, sw / w, sh / h)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return out, K


def color_jitter(
    images: Sequence[np.ndarray], brightness: float, contrast: float, saturation: float
) -> list[np.ndarray]:
    """The same photometric change for every image of a sample (so the photometric loss still holds):
    brightness and contrast factors around 1 (contrast about mid-grey), saturation about each pixel's
    grey value."""
    out = []
    for im in images:
        im = im * brightness
        im = (im - 0.5) * contrast + 0.5
        grey = im.mean(axis=2, keepdims=True)
        im = grey + (im - grey) * saturation
        out.append(np.clip(im, 0.0, 1.0).astype(np.float32))
    return out


@dataclass(frozen=True)
class Augmentation:
    """Random augmentation parameters; each transform keeps K consistent with the images.

    The defaults are both references' (SC-SfMLearner's and sc_depth_pl's training transforms): a
    horizontal flip with probability 0.5 and a zoom drawn in [1, 1.15] for x and y apart, cropped back
    at a random offset; no colour jitter (``brightness``, ``contrast``, ``saturation``: each a factor
    drawn in [1 - v, 1 + v]; 0 leaves the colours as they are). ``weakrect train`` adds jitter of 0.2
    (``data.colour_jitter``), which small datasets need (README)."""

    flip_prob: float = 0.5
    max_scale: float = 1.15
    brightness: float = 0.0
    contrast: float = 0.0
    saturation: float = 0.0

    def apply(
        self, images: list[np.ndarray], K: np.ndarray, rng: np.random.Generator, R: np.ndarray | None = None
    ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray | None]:
        """The augmented images, their K and the pair's rotation ``R`` between the two images' cameras
        (mirrored with them, ``M R M``; None stays None)."""
        # Draw every number first so that the stream of draws does not depend on the branches taken.
        flip = rng.random() < self.flip_prob
        scale = tuple(rng.uniform(1.0, self.max_scale, size=2))
        x0, y0 = rng.random(), rng.random()
        amounts = (self.brightness, self.contrast, self.saturation)
        jitter = rng.uniform(-1, 1, size=3) * amounts + 1.0
        if flip:
            images, K = flip_horizontal(images, K)
            if R is not None:
                R = MIRROR @ R @ MIRROR
        if self.max_scale > 1.0:
            images, K = scale_and_crop(images, K, scale, x0, y0)
        if any(amounts):
            images = color_jitter(images, *jitter)
        return images, K, R


# --- the dataset ------------------------------------------------------------------------------------


#: What a :class:`PairDataset` reads: a dataset folder, several, the pairs of an open dataset, or
#: a list of ``PairRef`` (the trainer's train or validation split).
PairSource = str | os.PathLike | PairReader | Sequence[str | os.PathLike] | Sequence[PairRef]


def source_refs(source: PairSource) -> list[PairRef]:
    """The pairs of ``source`` (see PairSource), in manifest order for dataset folders."""
    if isinstance(source, PairReader):
        return list(source.refs)
    if isinstance(source, (str, os.PathLike)):
        return list_pairs([source])
    items = list(source)
    if all(isinstance(r, PairRef) for r in items):
        return items
    if all(isinstance(p, (str, os.PathLike)) for p in items):
        return list_pairs(items)
    raise InputError("PairDataset takes dataset folders or PairRefs, not a mix or other objects")


def _augmentation(augment: bool | Augmentation | None) -> Augmentation | None:
    if isinstance(augment, Augmentation):
        return augment
    if augment is None or isinstance(augment, bool):
        return Augmentation() if augment else None
    raise InputError(f"augment must be a bool or an Augmentation, got {augment!r}")


class PairDataset(Dataset):
    """A torch Dataset of stored pairs with their intrinsics, for any DataLoader (workers included).

    Samples are ``{"img0", "img1": (3, H, W) float32, "K", "R": (3, 3) float32, "index": int}``:
    ``img0`` and ``img1`` are RGB normalised by :func:`normalize` (augmented first, in [0, 1]), so
    their values lie in [-0.45 / 0.225, 0.55 / 0.225] = [-2, 2.44]; ``denormalize`` gives [0, 1] back.
    ``K`` is the pinhole matrix of the returned images in pixels (OpenCV convention: the centre of
    the top-left pixel is (0, 0)), resized and augmented with them; ``R`` the rotation from img0's
    camera to img1's that the dataset stores (:func:`stored_rotation`: the estimated one in a raw
    dataset, about the identity in a rectified one; mirrored with a flip); ``index`` is the stored
    pair's position in ``refs`` (``read(index)`` gives the stored pair).

    ``source``: a dataset folder, a list of them, an open dataset (``weakrect.open_dataset``), or a
    list of ``PairRef``. ``size``: the (width, height) the images are resized to, K scaled to match
    (default: the first pair's stored size). ``augment``: True for the default
    :class:`Augmentation` (both references': flip, zoom of x and y apart and crop, the same for
    both images; no colour jitter), or an Augmentation (``Augmentation(brightness=0.2, ...)`` adds
    jitter). Raises InputError when there are no pairs, DatasetError when a shard is unreadable.

    ``len`` is the number of pairs; ``dataset[i]`` (``-len <= i < len``, IndexError outside, so a
    ``for`` loop ends) is sample i of the current epoch, which visits every pair once. By default
    index i is pair i (a DataLoader shuffles); with ``shuffle`` it is pair ``perm[i]`` of a
    permutation seeded by ``seed``. :meth:`at` takes a stream position (module docstring) instead:
    the trainer's way, samples fixed by (seed, position) whatever the workers.
    Augmentation is a pure function of (seed, position), so with a plain DataLoader call
    :meth:`set_epoch` before each epoch (as with ``DistributedSampler``; not seen by
    ``persistent_workers``) for new augmentations and a new permutation. HDF5 shards are opened
    lazily, once per process (reopened after a fork; a pickled dataset carries no handles).
    """

    def _one_stored_size(self) -> tuple[int, int]:
        """The (width, height) every dataset stores its pairs at (read from each one's first pair);
        InputError when they differ: resizing all to the first's would stretch the others' pairs."""
        first: dict[Path, int] = {}
        for i, ref in enumerate(self.pairs.refs):
            first.setdefault(Path(ref.shard).parent.parent, i)
        sizes: dict[tuple[int, int], list[str]] = {}
        for dataset, i in first.items():
            h, w = self.read(i)["image0"].shape[:2]
            sizes.setdefault((w, h), []).append(str(dataset))
        self.close()
        if len(sizes) > 1:
            listed = "; ".join(f"{w}x{h}: {', '.join(paths)}" for (w, h), paths in sizes.items())
            raise InputError(
                f"the datasets store their pairs at different sizes ({listed}); pass size=(width, height) to "
                f"read them all at one size"
            )
        return next(iter(sizes))

    def __init__(
        self,
        source: PairSource,
        size: tuple[int, int] | None = None,
        augment: bool | Augmentation | None = False,
        seed: int = 0,
        shuffle: bool = False,
    ):
        self.pairs = PairReader(source_refs(source))
        if not self.pairs.refs:
            raise InputError(
                "no pairs: the dataset(s) hold none (their preprocess run kept no pair; `weakrect inspect` shows "
                "why each candidate was dropped)"
            )
        self.augmentation = _augmentation(augment)
        self.seed = int(seed)
        self.shuffle = shuffle
        self.epoch = 0
        self._perm: tuple[int, np.ndarray] | None = None
        if size is None:
            size = self._one_stored_size()
        if len(size) != 2 or int(size[0]) < 1 or int(size[1]) < 1:
            raise InputError(f"PairDataset size must be (width, height) in pixels, both >= 1; got {tuple(size)}")
        self.size = (int(size[0]), int(size[1]))

    @property
    def refs(self) -> list[PairRef]:
        return self.pairs.refs

    def __len__(self) -> int:
        return len(self.pairs)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_perm"] = None
        return state

    def close(self) -> None:
        """Close this process's shard handles (a later read opens them again)."""
        self.pairs.close()

    def set_epoch(self, epoch: int) -> None:
        """Offset every position by ``epoch * len(self)``: epoch e's sample i is stream position
        ``e * len + i`` (its own permutation and augmentation). The trainer's stream stays at 0."""
        self.epoch = int(epoch)

    def read(self, item: int) -> dict[str, Any]:
        """The stored pair ``item`` as ``shards.read_pair`` returns it."""
        return self.pairs.read(item)

    def item_at(self, position: int) -> int:
        epoch, i = divmod(int(position), len(self.refs))
        if not self.shuffle:
            return i
        if self._perm is None or self._perm[0] != epoch:
            self._perm = (epoch, np.random.default_rng([self.seed, epoch]).permutation(len(self.refs)))
        return int(self._perm[1][i])

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Sample ``index`` (``-len .. len - 1``) of the epoch set by :meth:`set_epoch`; IndexError
        outside, so that iterating over the dataset ends."""
        n = len(self.refs)
        index = int(index)
        if not -n <= index < n:
            raise IndexError(f"pair {index} of a dataset of {n} pairs")
        return self.at(index % n + self.epoch * n)

    def at(self, position: int) -> dict[str, Any]:
        """The sample at stream ``position`` (>= 0; module docstring): pair ``item_at(position)``,
        augmented as that position is."""
        if position < 0:
            raise IndexError(f"stream positions are >= 0, got {position}")
        item = self.item_at(position)
        sample = self.sample(self.read(item), position)
        sample["index"] = item
        return sample

    def sample(self, pair: dict[str, Any], position: int | None = None) -> dict[str, torch.Tensor]:
        """What the networks see of a stored pair (as :meth:`read` returns it): ``img0``, ``img1`` and
        ``K`` as in the class docstring, at the dataset's size; augmented as stream ``position`` is
        when the dataset augments and a position is given, else as stored."""
        images = [np.asarray(pair[k], dtype=np.float32) / 255.0 for k in ("image0", "image1")]
        images, K = resize(images, pair["K"], *self.size)
        R = stored_rotation(pair)
        if self.augmentation is not None and position is not None:
            rng = np.random.default_rng([self.seed, 1, position])
            images, K, R = self.augmentation.apply(images, K, rng, R)
        sample = {
            f"img{i}": normalize(torch.from_numpy(np.ascontiguousarray(im.transpose(2, 0, 1))))
            for i, im in enumerate(images)
        }
        sample["K"] = torch.from_numpy(np.asarray(K, dtype=np.float32))
        sample["R"] = torch.from_numpy(np.asarray(R, dtype=np.float32))
        return sample


def stored_rotation(pair: dict[str, Any]) -> np.ndarray:
    """(3, 3) rotation from the stored image0's camera to image1's, ``R1 @ R @ R0.T``
    (CONVENTIONS.md): the pair's estimated rotation in a raw dataset (R0 = R1 = I), about the identity
    in a rectified one."""
    return np.asarray(pair["R1"], np.float64) @ np.asarray(pair["R"], np.float64) @ np.asarray(pair["R0"], np.float64).T


def _worker_init(_: int) -> None:
    # Ctrl-C and SIGTERM are the main process's to handle (it finishes the step and saves a
    # checkpoint); a worker killed by one, as when a terminal, Slurm, systemd or `docker stop`
    # signals the whole process group, would make the loader fail before the checkpoint is written.
    # The workers still end with the main process (the loader's shutdown, or its watchdog). (No
    # cv2.setNumThreads here: in a forked child of a process that used OpenCV's thread pool it never
    # returns.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class _Stream(Dataset):
    """A dataset's stream positions as a Dataset (``PairDataset`` indexes one epoch only)."""

    def __init__(self, dataset: PairDataset) -> None:
        self.dataset = dataset

    def __getitem__(self, position: int) -> dict[str, Any]:
        return self.dataset.at(int(position))


def make_loader(
    dataset: PairDataset,
    batch_size: int,
    start: int,
    stop: int,
    num_workers: int = 0,
    start_method: str | None = None,
    pin_memory: bool = False,
) -> DataLoader:
    """Batches of stream positions ``start .. stop - 1`` in order (see the module docstring). At most
    as many loader processes as this process may use cores (``num_workers`` above it only adds
    processes that wait, and torch's warning about them); the samples are the same for any number."""
    num_workers = min(num_workers, usable_cores())
    return DataLoader(
        _Stream(dataset),
        batch_size=batch_size,
        sampler=range(start, stop),
        num_workers=num_workers,
        multiprocessing_context=start_method if num_workers > 0 else None,
        worker_init_fn=_worker_init if num_workers > 0 else None,
        pin_memory=pin_memory,
    )
