"""Encoder initialisation: torchvision's ResNet-18 ImageNet weights (as a state dict: torchvision
itself is not needed), a state-dict file, or none.

``imagenet`` reads the weights from the torch hub cache, fetching them once when online. Offline it
fails within seconds with a message saying what to do; ``auto`` (the default, as the references
pretrain their encoders) falls back to random initialisation instead, and says so.
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import socket
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import torch

from ..errors import InputError, WeakrectError
from ..io import atomic
from .resnet import load_torchvision_state

log = logging.getLogger("weakrect")

IMAGENET_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"  # torchvision's IMAGENET1K_V1
IMAGENET_SHA256_PREFIX = "f37072fd"  # torchvision's names carry the first 8 hex digits of the file's SHA-256
CONNECT_TIMEOUT_S = 5.0
READ_TIMEOUT_S = 30.0  # a transfer that stalls this long fails instead of hanging
CHOICES = ("auto", "imagenet", "none")


def imagenet_cache_path() -> Path:
    """Where torch's hub keeps the ImageNet weights (``$TORCH_HOME/hub/checkpoints/``)."""
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(IMAGENET_URL).path).name


def _reachable(url: str, timeout: float) -> str | None:
    """None when ``url``'s host accepts a connection within ``timeout``, else why not."""
    parts = urlparse(url)
    host = parts.hostname or ""
    try:
        with socket.create_connection((host, parts.port or (80 if parts.scheme == "http" else 443)), timeout=timeout):
            return None
    except OSError as exc:
        return f"{host} cannot be reached ({exc})"


def fetch_file(url: str, path: Path, sha256_prefix: str | None = None, timeout: float = READ_TIMEOUT_S) -> None:
    """Download ``url`` to ``path``, creating its folder: into a ``.partial`` file beside it, checked
    (the length the server announced, the SHA-256's leading hex digits when given), flushed to disk
    and renamed (``weakrect.io.atomic``), so an interrupted or corrupt transfer never leaves a file at
    ``path``. A connection or read that stalls for ``timeout`` seconds fails. Raises WeakrectError
    (exit code 1) on any failure, a folder that cannot be made included."""
    path = Path(path)
    digest, received = hashlib.sha256(), 0
    request = urllib.request.Request(url, headers={"User-Agent": "weakrect"})
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic.atomic_path(path, unique=True) as partial:
            with urllib.request.urlopen(request, timeout=timeout) as response, open(partial, "wb") as out:
                announced = response.headers.get("Content-Length")
                size = f"{int(announced) / 1e6:.1f} MB" if announced and announced.isdigit() else "size unknown"
                log.info("fetching %s (%s) into %s", url, size, path)
                while chunk := response.read(1 << 20):
                    out.write(chunk)
                    digest.update(chunk)
                    received += len(chunk)
            if announced and announced.isdigit() and received != int(announced):
                raise WeakrectError(f"fetching {url}: received {received} bytes of the {announced} announced")
            if sha256_prefix and not digest.hexdigest().startswith(sha256_prefix):
                raise WeakrectError(
                    f"fetching {url}: the file's SHA-256 {digest.hexdigest()[:16]}... does not start with "
                    f"{sha256_prefix}"
                )
    except (OSError, ValueError, http.client.HTTPException) as exc:  # URLError and timeouts are OSErrors
        raise WeakrectError(f"fetching {url} failed: {exc}") from exc


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def imagenet_state(timeout: float = CONNECT_TIMEOUT_S) -> dict[str, torch.Tensor]:
    """The ImageNet ResNet-18 state dict, from the hub cache or fetched into it (its folder created,
    the file's hash checked, also a cached file's: a damaged one is fetched again); InputError
    offline, WeakrectError when the transfer fails."""
    path = imagenet_cache_path()
    if path.is_file() and not _sha256(path).startswith(IMAGENET_SHA256_PREFIX):
        log.warning("%s does not hash to its name's %s (damaged): fetching it again", path, IMAGENET_SHA256_PREFIX)
        path.unlink()
    if not path.is_file():
        problem = _reachable(IMAGENET_URL, timeout)
        if problem:
            raise InputError(
                f"--pretrained imagenet: the weights are not in the torch hub cache ({path}) and {problem}; "
                f"download {IMAGENET_URL} to that path, or pass --pretrained FILE, or --pretrained none"
            )
        try:
            fetch_file(IMAGENET_URL, path, IMAGENET_SHA256_PREFIX)
        except WeakrectError as exc:
            raise WeakrectError(f"--pretrained imagenet: {exc}") from exc
    return load_torchvision_state(path)


def encoder_weights(choice: str | None) -> tuple[dict[str, torch.Tensor] | None, str]:
    """The state dict to initialise the encoders with, and what it was (recorded in the run).

    ``choice``: ``auto`` / None (ImageNet when it can be had, else random, with a warning),
    ``imagenet`` (fails fast offline), ``none``, or a path to a torchvision state-dict file.
    """
    if choice in (None, "auto"):
        try:
            return imagenet_state(), f"imagenet ({imagenet_cache_path()})"
        except WeakrectError as exc:  # offline, or the transfer failed
            log.warning("training from random initialisation: %s", exc)
            return None, "none (ImageNet weights unavailable)"
    if choice == "imagenet":
        return imagenet_state(), f"imagenet ({imagenet_cache_path()})"
    if choice == "none":
        return None, "none"
    state = load_torchvision_state(choice)
    log.info(
        "initialising the encoders from %s (the ResNet-18 in it); the decoders and the pose head start from random "
        "initialisation: to continue a run, train it with --resume",
        choice,
    )
    return state, f"file {choice} (encoders)"
