"""The paper's comparison, reproducible on a CPU: depth trained on raw pairs, on weakly rectified
pairs, and on raw pairs with the Auto-Rectify Network, scored on held-out frames with exact depth.

    weakrect experiment OUT [--seeds 0,1] [--steps 300] [--arms raw,rectified,raw-arn]
    weakrect experiment OUT --frames RAW_ROOT --eval FRAMES     (a user's own sequences)

By default it renders a rotation-heavy handheld walk through the synthetic room (``synthetic``, exact
depth) and 30 frames of another walk through it (the held-out frames). ``walk`` picks the walk as
drawn, its sideways mirror, or both (``ExperimentSettings.walk``): a pose network that cannot yet
turn explains the raw pairs' yaw by sideways motion and a depth to match, which on the default walk
puts near things far; ``scene`` the room it walks through (``SCENES``: the plain room, a cluttered
one with near furniture on every side, or the room with some 60 smaller things in it, so that no one
plane fills most of a view). Each run records whether its pairs turn with their sideways motion
(``motion["pairs"]``) and its held-out disparity's correlation with the truth (``disparity_corr``);
``bench/walks.py`` compares the walks (the coupling alone does not decide the sign). ``preprocess``
makes two datasets of the same pairs that differ only in the rectification (``--no-rectify`` for
the raw one).
Each arm trains with the same seeds, budget and recipe where they are comparable:

* ``raw``: the raw pairs, SC-SfMLearner's pair recipe (``sc-pairs``): the paper's "Original";
* ``rectified``: the rectified pairs, the same recipe;
* ``raw-arn``: the raw pairs, sc_depth_pl's V2 recipe with the ARN (``sc-v2-arn``; its triplet
  loss passes no gradient into the rotation before rectification, ``loss.rot_triplet_detach``:
  sc_depth_pl's inflates that rotation without bound on pairs that turn less than its margin).

Every arm is scored on the held-out frames at each checkpoint (the curves) and at the end
(``evaluate``: median-scaled, against a constant-depth prediction), and its networks' motion on
their own training pairs against the pairs' estimated poses (``motion_agreement``: per camera axis,
how much of the rotation the pose network reproduces, and the share of pairs whose translation it
points the right way), which tells whether a network learned the geometry or another explanation.
Writes ``OUT/results.json`` after every finished run (a rerun skips finished runs and resumes an interrupted one) and
``OUT/results.png``: held-out AbsRel over steps per arm, and the final table.

What the held-out scores depend on besides the weights (the frames, by folder and their files'
names and sizes, ``eval_stride`` and ``protocol``: ``heldout_identity``) is recorded with every run
and its curve; a rerun that would score otherwise scores the finished runs again, their curves
included, where the weights of every curve step are kept (``--set runtime.keep_checkpoints=true``),
and is refused before any work where they are not (InputError naming what changed).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .. import synthetic
from ..errors import ConfigError, InputError, OutputMismatchError
from ..io import atomic
from ..preprocess import PreprocessConfig, preprocess
from ..preprocess.filters import FilterConfig
from ..preprocess.rectify import aspect_distortion, width_at_aspect
from .config import ARN_RECIPE, PAIR_RECIPE, TrainConfig, resolve_train_config
from .evaluate import METRICS, evaluate, find_frames, motion_agreement
from .protocols import PROTOCOLS
from .trainer import CHECKPOINT_DIR, MODEL, load_checkpoint, train

log = logging.getLogger("weakrect")

ARMS = {  # name: (dataset, recipe)
    "raw": ("raw", PAIR_RECIPE),
    "rectified": ("rectified", PAIR_RECIPE),
    "raw-arn": ("raw", ARN_RECIPE),
}


# walk: its sequences' folders under OUT/data/frames
WALKS = {"handheld": ("room",), "mirrored": ("room-mirrored",), "both": ("room", "room-mirrored")}
# scene: the options of synthetic.make_scene it is rendered with; "room": furniture 1 m or more from
# where the camera goes, so its depth varies little (median 3.1 m, inverse depth std / mean 0.14 on
# the default walk's key frames; the 7-Scenes excerpt: 1.7 m, 0.29); "cluttered": a free-standing
# piece beside every side of that region, 0.4 m or more from it (3.0 m, 0.43); "objects": the room
# with some 60 smaller boxes on its floor, its furniture and its walls (synthetic.make_scene's
# objects), so that the largest plane of a key frame holds about half of its pixels, not three
# quarters (the 7-Scenes excerpt's: a third)
SCENES: dict[str, dict[str, Any]] = {"room": {}, "cluttered": {"cluttered": True}, "objects": {"objects": True}}


@dataclass(frozen=True)
class ExperimentSettings:
    """What the comparison trains on and for how long (recorded in ``results.json``)."""

    arms: tuple[str, ...] = ("raw", "rectified", "raw-arn")
    seeds: tuple[int, ...] = (0, 1)
    steps: int = 300
    batch_size: int = 8
    # the pairs' stored and trained size; None: SHORT_SIDE px on the short side, the long side at the
    # frames' aspect (128x96 for the rendered walk's 320x240), see training_size
    width: int | None = None
    height: int | None = None
    eval_every: int = 50  # steps between held-out evaluations (the curves)
    # every n-th held-out frame is scored (--eval-stride; 2: the README's figures were measured so)
    eval_stride: int = 2
    # the rendered walk: a handheld camera at 30 Hz turns more than it moves, as NYUv2's does (key
    # frames 5 apart: 1.75 deg and 5 cm; at 0.5 deg a frame 400 steps did not learn depth at all)
    frames: int = 160
    render_size: tuple[int, int] = (320, 240)
    rot_deg_per_frame: float = 0.35
    trans_m_per_frame: float = 0.01
    every: int = 5
    k: int = 5
    # "handheld": the walk as drawn (it mostly circles a point in front of the camera: the yaw turns
    # against the sideways motion, synthetic.yaw_sideways_agreement -0.57); "mirrored": the same
    # walk with every step's sideways motion reversed (+0.59, see synthetic.mirror_sideways; the
    # 7-Scenes excerpt +0.29); "both": the two as two sequences
    walk: str = "handheld"
    scene: str = "room"
    heldout_frames: int = 30
    # how the held-out frames' depth is read and scored (weakrect.train.protocols; the rendered
    # walk's depth is in millimetres, as 7-Scenes')
    protocol: str = "7scenes"
    threads: int | None = None
    num_workers: int = 1
    precision: str = "auto"
    pretrained: str = "auto"
    extra: dict[str, Any] = field(default_factory=dict)  # more training settings, by section

    def validate(self) -> None:
        unknown = sorted(set(self.arms) - set(ARMS))
        if unknown:
            raise ConfigError(f"unknown arm(s) {', '.join(unknown)}; known: {', '.join(ARMS)}")
        if self.walk not in WALKS:
            raise ConfigError(f"unknown walk {self.walk!r}; known: {', '.join(WALKS)}")
        if self.scene not in SCENES:
            raise ConfigError(f"unknown scene {self.scene!r}; known: {', '.join(SCENES)}")
        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"unknown protocol {self.protocol!r}; known: {', '.join(PROTOCOLS)}")
        if not (self.rot_deg_per_frame >= 0 and self.trans_m_per_frame > 0):
            raise ConfigError("the rendered walk needs a rotation per frame >= 0 deg and a translation > 0 m")
        if self.every < 1 or self.k < 1:
            raise ConfigError("the experiment needs every >= 1 and k >= 1")
        if not self.seeds or self.steps < 1 or self.eval_every < 1 or self.eval_stride < 1:
            raise ConfigError(
                "the experiment needs at least one seed, --steps >= 1, --eval-every >= 1 and --eval-stride >= 1"
            )
        if (self.width is None) != (self.height is None) or min(self.width or 32, self.height or 32) < 32:
            raise ConfigError("give both --width and --height (each at least 32 px), or neither")


SHORT_SIDE = 96  # px: the trained size's short side when none is given


def training_size(frame_sizes: dict[str, tuple[int, int]], s: ExperimentSettings) -> tuple[int, int]:
    """The size the pairs are stored and trained at: ``s.width`` x ``s.height`` when given, else
    ``SHORT_SIDE`` px on the short side and the long side at the frames' aspect, rounded to 8 px
    (640x480 and 320x240: 128x96; 1242x375: 320x96; 1920x1080: 168x96; 1080x1920: 96x168).

    ``frame_sizes``: each sequence's (width, height); without a size given, the aspect most of them
    share decides it. Every sequence's frames must fit the size within the preprocess filter's
    aspect limit, or all its pairs would be rejected as ``aspect_distorted``: raises InputError
    naming the sequences that do not, and a size that would fit each.
    """
    if not frame_sizes:
        raise InputError("no frames to size the training pairs by")
    limit = FilterConfig(**_FILTER).max_aspect_distortion

    def fitting(size: tuple[int, int]) -> tuple[int, int]:
        w, h = size
        if w >= h:
            return width_at_aspect(size, SHORT_SIDE, 8), SHORT_SIDE
        return SHORT_SIDE, width_at_aspect((h, w), SHORT_SIDE, 8)

    if s.width is not None and s.height is not None:
        target = (s.width, s.height)
    else:
        # the aspect of most sequences (by name order on a tie)
        aspects = [round(w / h, 2) for w, h in frame_sizes.values()]
        common = max(sorted(set(aspects)), key=aspects.count)
        target = fitting(next(size for size, a in zip(frame_sizes.values(), aspects) if a == common))
    bad = {name: size for name, size in frame_sizes.items() if aspect_distortion(size, target) > limit}
    if bad:
        listed = ", ".join(
            f"{name} ({w}x{h}: try --width {fitting((w, h))[0]} --height {fitting((w, h))[1]})"
            for name, (w, h) in sorted(bad.items())
        )
        raise InputError(
            f"pairs stored at {target[0]}x{target[1]} would stretch the frames of {listed} by more than the "
            f"filter's {limit:.0%} (filter.max_aspect_distortion), so every pair would be rejected; the "
            "experiment trains every sequence at one size: give a --width / --height that fits, or run "
            "sequences of another aspect in their own experiment"
        )
    return target


def frame_sizes(
    frames: str | Path | None, s: ExperimentSettings, intrinsics: np.ndarray | None = None
) -> dict[str, tuple[int, int]]:
    """Each trained-on sequence's frame size: the rendered walk's, or read from the headers of
    ``frames`` (a user's sequences, validated as ``preprocess`` does, with ``intrinsics`` for every
    sequence when given, as its ``--intrinsics``: InputError when bad)."""
    if frames is None:
        return {name: tuple(s.render_size) for name in WALKS[s.walk]}
    from ..io.sequences import discover_sequences
    from ..preprocess.driver import plan_sequences

    plans = plan_sequences(discover_sequences(frames, intrinsics), s.every)
    return {p.sequence.name: tuple(p.image_size) for p in plans if p.image_size is not None}


# 320x240 renders hold fewer features than full-size frames
_FILTER = {"min_matches": 40, "min_inliers": 30}


def _preprocess_config(s: ExperimentSettings, rectify: bool) -> PreprocessConfig:
    return PreprocessConfig.from_dict(
        {
            "sampling": {"every": s.every, "k": s.k},
            "rectify": {"width": s.width, "height": s.height, "rectify": rectify},
            "filter": _FILTER,
            "execution": {"jobs": 2},
        }
    )


def rendered_scene(folder: Path) -> str:
    """The scene (a key of ``SCENES``) a walk in ``folder`` was rendered in, by its ``render.json``; a
    walk rendered before scenes were recorded is in the room."""
    record = folder / "render.json"
    return json.loads(record.read_text())["scene"] if record.is_file() else "room"


def _render_walk(folder: Path, walk: np.ndarray, s: ExperimentSettings, every: int = 1) -> None:
    """Render ``walk`` (every ``every``-th frame) into ``folder`` in the settings' scene, or check the
    walk rendered there earlier: one rendered with other settings (its poses, its size or its scene
    differ) is refused, as its datasets and runs would be mistaken for this walk's."""
    from ..io.frames import image_size_from_header

    last = folder / f"frame-{(len(walk) - 1) // every * every:06d}.pose.txt"
    if not last.is_file():
        # the record first: a render cut short is started again, whatever it says
        folder.mkdir(parents=True, exist_ok=True)
        atomic.write_json(folder / "render.json", {"scene": s.scene})
        synthetic.render_sequence(
            folder, len(walk), *s.render_size, seed=0, every=every, trajectory=walk, scene_options=SCENES[s.scene]
        )
        return
    poses = sorted(folder.glob("frame-*.pose.txt"))
    same = (
        rendered_scene(folder) == s.scene
        and len(poses) == len(walk[::every])
        and image_size_from_header(folder / "frame-000000.color.png") == tuple(s.render_size)
        and np.allclose([np.loadtxt(f) for f in poses], walk[::every], atol=1e-6)
    )
    if not same:
        raise InputError(
            f"{folder} holds a walk rendered with other settings (frames, size, rotation or translation "
            "per frame, scene) than this experiment's; use another OUT for it"
        )


def prepare_data(
    out: Path,
    s: ExperimentSettings,
    frames: str | Path | None = None,
    eval_frames: str | Path | None = None,
    intrinsics: np.ndarray | None = None,
) -> dict[str, Path]:
    """The raw sequences, the held-out frames, and the raw and rectified datasets of the same pairs
    (``intrinsics``: K of every sequence of ``frames``, as ``preprocess --intrinsics``). An OUT whose
    datasets were made from other frames or settings is refused (preprocess refuses a dataset of another
    fingerprint before it touches it; the rectified one is made, or checked, first)."""
    data = out / "data"
    suffix = ""
    if frames is None:
        suffix = "" if s.walk == "handheld" else f"-{s.walk}"
        for name in WALKS[s.walk]:
            folder = data / "frames" / name
            walk = synthetic.handheld_trajectory(s.frames, 0, s.rot_deg_per_frame, s.trans_m_per_frame)
            if name == "room-mirrored":
                walk = synthetic.mirror_sideways(walk)
            _render_walk(folder, walk, s)
        # one walk: its folder; both: the folder of both sequences
        frames = data / "frames" / WALKS[s.walk][0] if len(WALKS[s.walk]) == 1 else data / "frames"
    if eval_frames is None:
        eval_frames = out / "heldout"
        _render_walk(eval_frames, synthetic.handheld_trajectory(2 * s.heldout_frames, seed=7), s, every=2)
    paths = {"frames": Path(frames), "eval": Path(eval_frames)}
    for name, rectify in (("rectified", True), ("raw", False)):
        paths[name] = data / f"{name}{suffix}"
        try:
            manifest = preprocess(frames, paths[name], _preprocess_config(s, rectify), intrinsics=intrinsics)
        except OutputMismatchError as exc:  # refused before it touched the dataset
            # preprocess offers its --overwrite, which the experiment has not: OUT's runs were trained on it
            runs = out / "runs"
            trained = f", and the runs in {runs} were trained on it" if runs.is_dir() and any(runs.iterdir()) else ""
            raise InputError(
                f"{paths[name]} holds a dataset made from other frames or settings (--frames, their files, "
                f"--intrinsics, --every, --k, --width / --height, or another weakrect version) than this "
                f"experiment's{trained}; use another OUT for this experiment (or delete {out} to start it "
                "again there)"
            ) from exc
        if manifest["num_pairs"] == 0:
            totals = manifest["totals"]
            why = ", ".join(f"{n} {reason}" for reason, n in totals["rejected"].items() if n)
            raise InputError(
                f"no pair of {frames} was kept ({totals['candidate_pairs']} candidates: {why or 'none rejected'}; "
                f"{paths[name]}/manifest.json has them by sequence); the comparison needs training pairs"
            )
    return paths


def ground_truth_problem(frames: str | Path, intrinsics: np.ndarray | None = None) -> str | None:
    """Why ``weakrect stats`` cannot read the ground truth of ``frames`` (a folder with poses but without
    depth, as KITTI odometry ships: no flow profile from the ground truth), or None where it can or
    where there is none (it measures the matches then)."""
    from ..io.groundtruth import find_gt_sequences

    folder = Path(frames)
    try:
        find_gt_sequences(folder, None, intrinsics) if folder.is_dir() else None
    except InputError as exc:
        return str(exc)
    return None


def flow_profile(
    frames: str | Path, every: int, intrinsics: np.ndarray | None = None, without_truth: str | None = None
) -> dict[str, Any]:
    """How the trained-on frames move (``weakrect stats`` on key frames ``every`` apart: their ground
    truth where they have it, else their matches): the pairs' mean rotational and translational flow
    and depth parallax (the translational flow no single depth explains), in source pixels, and
    ``rotation_over_parallax``, the rotational flow the raw arm's pose network must account for
    against the flow its depth network learns from (README, "How much the walk turns": it does not
    decide alone whether the raw arm learns depth; in the cluttered room at 5.2 its depth stayed
    inverted).

    ``without_truth`` (``ground_truth_problem``'s answer): the frames have ground truth that cannot be
    read (poses without depth), so their matches are measured, and ``note`` says why. The profile is
    informational: where stats cannot measure it, it is skipped with a logged warning, and ``skipped``
    says why (never an error of the experiment)."""
    from ..stats import compute_stats

    try:
        if without_truth is None:
            st = compute_stats(frames, every=every, intrinsics=intrinsics)
        else:
            st = _matched_stats(Path(frames), every, intrinsics)
    except InputError as exc:
        log.warning("the training frames' flow profile is skipped: %s", exc)
        return {"source": None, "every": every, "skipped": str(exc)}
    rot, trans, parallax = (st[f"{k}_px_mean"] for k in ("rot_flow", "trans_flow", "depth_parallax"))
    profile = {
        "source": st["source"],
        "every": every,
        "num_pairs": st["num_pairs"],
        "rot_flow_px": rot,
        "trans_flow_px": trans,
        "depth_parallax_px": parallax,
        "rotation_over_parallax": rot / parallax if rot is not None and parallax else None,
    }
    if without_truth is not None:
        profile["note"] = f"measured on the matches: the frames' ground truth cannot be read ({without_truth})"
    return profile


def _matched_stats(frames: Path, every: int, intrinsics: np.ndarray | None) -> dict[str, Any]:
    """What ``weakrect stats`` measures on raw sequences without ground truth (adjacent key frames,
    matched), for frames whose ground truth it cannot read."""
    from ..stats.measure import raw_match_pairs
    from ..stats.pairs import PairStats
    from ..stats.summary import summarise

    pairs = [p for p in raw_match_pairs(frames, every, 0, 0, intrinsics) if isinstance(p, PairStats)]
    if not pairs:
        raise InputError(f"{frames}: no pair of key frames could be matched")
    return {"source": "matches", **summarise(pairs)}


def heldout_identity(folder: str | Path, s: ExperimentSettings, out: Path | None = None) -> dict[str, Any]:
    """What a held-out score depends on besides the weights: the frames (their ``folder``, relative to
    ``out`` when inside it, and ``files``, a hash of their colour and depth files' names and sizes),
    ``stride`` (``s.eval_stride``: every n-th of ``num_frames`` is scored, ``num_scored``) and
    ``protocol``. A folder without frames yet (the held-out walk before it is rendered) has no ``files``."""
    from ..io.depth import StackedDepth

    path = Path(folder).resolve()
    shown = str(path)
    if out is not None and path.is_relative_to(Path(out).resolve()):
        shown = str(path.relative_to(Path(out).resolve()))
    identity: dict[str, Any] = {"folder": shown, "stride": s.eval_stride, "protocol": s.protocol}
    try:
        frames = find_frames(path)
    except InputError:
        return identity
    digest = hashlib.sha256()
    for frame in frames:
        for file in (frame.color, frame.depth):
            index = file.index if isinstance(file, StackedDepth) else ""
            file = file.path if isinstance(file, StackedDepth) else file
            digest.update(f"{file.relative_to(path)}\t{index}\t{file.stat().st_size}\n".encode())
    return {
        **identity,
        "num_frames": len(frames),
        "num_scored": len(frames[:: s.eval_stride]),
        "files": digest.hexdigest()[:16],
    }


def _legacy_identity(previous: dict[str, Any]) -> dict[str, Any] | None:
    """The held-out identity of an experiment recorded before identities were: its folder as given,
    its stride and protocol (the files unknown)."""
    if not previous.get("data", {}).get("eval"):
        return None
    settings = previous.get("settings", {})
    return {
        "folder": str(Path(previous["data"]["eval"]).resolve()),
        "stride": settings.get("eval_stride", 2),
        "protocol": settings.get("protocol", "7scenes"),
    }


def heldout_changes(old: dict[str, Any] | None, new: dict[str, Any], out: Path) -> list[str]:
    """What differs between the held-out identities ``old`` (what a run was scored on; None: unknown,
    taken as unchanged) and ``new``, in words; only what both record is compared."""
    if old is None:
        return []

    def where(identity: dict[str, Any]) -> Path:
        folder = Path(identity["folder"])
        return folder if folder.is_absolute() else (out / folder).resolve()

    changes = []
    if where(old) != where(new):
        changes.append(f"held-out frames {old['folder']}, now {new['folder']}")
    elif old.get("files") and new.get("files") and old["files"] != new["files"]:
        changes.append(
            f"the frames of {new['folder']} changed ({old.get('num_frames')} then, {new.get('num_frames')} now; "
            "their names or sizes differ)"
        )
    if old.get("stride", new["stride"]) != new["stride"]:
        changes.append(f"--eval-stride {old['stride']}, now {new['stride']}")
    if old.get("protocol", new["protocol"]) != new["protocol"]:
        changes.append(f"--protocol {old['protocol']}, now {new['protocol']}")
    return changes


def _curve(values: list[dict[str, float]]) -> dict[str, list[float]]:
    return {"step": [v["step"] for v in values], "abs_rel": [v["abs_rel"] for v in values]}


def _run_dir(out: Path, arm: str, seed: int) -> Path:
    return out / "runs" / f"{arm}-seed{seed}"


CURVE = "curve.json"  # in a run folder: the held-out scores of its checkpoints and what they were scored on


def _read_curve(run: Path) -> tuple[list[dict[str, float]], dict[str, Any] | None]:
    """A run folder's curve points and their held-out identity (None: recorded before identities were)."""
    if not (run / CURVE).is_file():
        return [], None
    stored = json.loads((run / CURVE).read_text())
    if isinstance(stored, list):
        return stored, None
    return stored["curve"], stored["heldout"]


def _write_curve(run: Path, curve: list[dict[str, float]], heldout: dict[str, Any]) -> None:
    atomic.write_json(run / CURVE, {"heldout": heldout, "curve": sorted(curve, key=lambda c: c["step"])})


def _step_weights(run: Path, steps: Sequence[int]) -> tuple[dict[int, Path], list[int]]:
    """The weights a run had at each of ``steps``: its kept checkpoints (``runtime.keep_checkpoints``)
    and its ``model.pt`` for the step it holds; and the steps whose weights are gone."""
    found: dict[int, Path] = {}
    model_step = None
    for step in steps:
        kept = run / CHECKPOINT_DIR / f"step_{step:07d}.pt"  # as the trainer names them
        if kept.is_file():
            found[step] = kept
            continue
        if model_step is None and (run / MODEL).is_file():
            model_step = int(load_checkpoint(run / MODEL)["step"])
        if step == model_step:
            found[step] = run / MODEL
    return found, [step for step in steps if step not in found]


def _score(model: Any, data: dict[str, Path], s: ExperimentSettings) -> dict[str, Any]:
    return evaluate(model, data["eval"], protocol=s.protocol, stride=s.eval_stride, precision="fp32")


def _rescored_curve(
    run: Path, curve: list[dict[str, float]], data: dict[str, Path], s: ExperimentSettings
) -> tuple[list[dict[str, float]], dict[int, dict[str, Any]]]:
    """``curve`` scored again on ``data["eval"]`` from the weights of each of its steps, and the scores
    by step; InputError where some step's weights are gone (``run_comparison`` checks that first)."""
    weights, gone = _step_weights(run, [c["step"] for c in curve])
    if gone:
        raise InputError(
            f"{run}: the weights of steps {', '.join(map(str, gone))} are not kept; cannot score them again"
        )
    scores = {step: _score(path, data, s) for step, path in weights.items()}
    return [{"step": step, "abs_rel": scores[step]["abs_rel"]} for step in sorted(scores)], scores


def _scores_of(scores: dict[str, Any]) -> dict[str, Any]:
    """What a run records of its final held-out evaluation."""
    return {
        "metrics": {k: scores[k] for k in METRICS},
        "num_images": scores["num_images"],
        "disparity_corr": scores.get("disparity_corr"),
        "constant_depth": {k: scores["constant_depth"][k] for k in METRICS},
    }


def arm_config(
    s: ExperimentSettings, arm: str, seed: int, dataset: Path, run: Path, resume: bool, progress: bool
) -> TrainConfig:
    """The training settings of one arm and seed: its recipe, the experiment's budget and sizes, then
    ``--set`` (``s.extra``); validated (ConfigError)."""
    overrides = {
        "data": {"batch_size": s.batch_size, "width": s.width, "height": s.height},
        "model": {"pretrained": s.pretrained},
        "optim": {"steps": s.steps, "seed": seed},
        "runtime": {
            "checkpoint_every": s.eval_every,
            "log_every": 10,
            "threads": s.threads,
            "num_workers": s.num_workers,
            "precision": s.precision,
            "progress": progress,
        },
    }
    cfg = resolve_train_config(
        ARMS[arm][1], {"datasets": [str(dataset)], "out": str(run), "resume": resume}, overrides, s.extra
    )
    cfg.validate()
    return cfg


def run_one(
    out: Path,
    arm: str,
    seed: int,
    data: dict[str, Path],
    s: ExperimentSettings,
    progress: Callable[..., None] | None,
    heldout: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train and score one arm with one seed (resumed when an earlier attempt was interrupted).

    ``heldout``: the held-out identity of ``data["eval"]`` under ``s`` (``heldout_identity``, computed
    when not given); a resumed run's curve points scored otherwise are scored again first, from their
    kept weights (InputError where they are gone)."""
    heldout = heldout or heldout_identity(data["eval"], s, out)
    run = _run_dir(out, arm, seed)
    dataset, recipe = ARMS[arm]
    resume = (run / "checkpoints" / "last.pt").is_file()
    if not resume and run.exists():  # interrupted before its first checkpoint: start it again
        shutil.rmtree(run)
    cfg = arm_config(s, arm, seed, data[dataset], run, resume, progress is not None)
    curve, scored_on = _read_curve(run)
    scored: dict[int, dict[str, Any]] = {}  # step -> scores of the weights saved at that step
    if curve and heldout_changes(scored_on, heldout, out):
        curve, scored = _rescored_curve(run, curve, data, s)
        _write_curve(run, curve, heldout)

    def on_progress(event: str, **info: Any) -> None:
        if progress is not None:
            progress(event, **info)
        step = info.get("step")
        # the curve's steps: every eval_every-th and the last; not the checkpoint an interruption saves
        on_schedule = step is not None and (step % s.eval_every == 0 or step == s.steps)
        if event == "checkpoint" and on_schedule and not any(c["step"] == step for c in curve):
            scored[step] = _score(info["model"], data, s)
            curve.append({"step": step, "abs_rel": scored[step]["abs_rel"]})
            _write_curve(run, curve, heldout)

    t0 = time.perf_counter()
    result = train(cfg, progress=on_progress)
    # the final save was scored as a checkpoint, unless a resumed run had scored it before
    scores = scored.get(result.step) or _score(run / MODEL, data, s)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r.get("split") == "train"]
    config = json.loads((run / "config.json").read_text())
    return {
        "arm": arm,
        "seed": seed,
        "recipe": recipe,
        "dataset": dataset,
        "steps": result.step,
        "seconds": round(time.perf_counter() - t0, 1),
        "steps_per_s": round(result.steps_per_s, 3),
        "precision": config["precision"],
        "initialised_from": config["initialised_from"],
        "final_loss": float(np.mean([r["loss"] for r in train_rows[-5:]])),
        **_scores_of(scores),
        # the networks' motion on their own training pairs against the pairs' estimated poses
        "motion": motion_agreement(run / MODEL, str(data[dataset])),
        "curve": _curve(sorted(curve, key=lambda c: c["step"])),
        "heldout": heldout,  # what the metrics and the curve were scored on
        "loss_curve": {"step": [r["step"] for r in train_rows], "loss": [r["loss"] for r in train_rows]},
    }


def _rescore(out: Path, run: dict[str, Any], data: dict[str, Path], s: ExperimentSettings, heldout: dict[str, Any]):
    """A finished run scored again on ``data["eval"]`` under ``s`` (its curve from its kept weights,
    its final metrics from its model), without training; the run's record, updated."""
    folder = _run_dir(out, run["arm"], run["seed"])
    points = [{"step": st, "abs_rel": v} for st, v in zip(run["curve"]["step"], run["curve"]["abs_rel"])]
    curve, scores = _rescored_curve(folder, points, data, s)
    final = scores.get(run["steps"]) or _score(folder / MODEL, data, s)
    _write_curve(folder, curve, heldout)
    return {**run, **_scores_of(final), "curve": _curve(curve), "heldout": heldout}


def _refuse_unrescorable(out: Path, runs: dict[tuple[str, int], list[int]], scored_on, heldout) -> None:
    """InputError, before any work, where runs scored otherwise than ``heldout`` (``scored_on``: by run)
    cannot be scored again: the weights of some of their curve's steps (``runs``) are not kept."""
    stale = {}
    for key, steps in runs.items():
        changes = heldout_changes(scored_on[key], heldout, out)
        if changes:
            gone = _step_weights(_run_dir(out, *key), steps)[1]
            if gone:
                stale[key] = (changes, gone)
    if not stale:
        return
    changes = list(dict.fromkeys(c for cs, _ in stale.values() for c in cs))
    listed = ", ".join(
        f"{arm}-seed{seed} (steps {', '.join(map(str, gone))})" for (arm, seed), (_, gone) in stale.items()
    )
    raise InputError(
        f"the runs in {out / 'runs'} were scored otherwise than this experiment would score them "
        f"({'; '.join(changes)}), and their curves cannot be scored again: the weights of {listed} were not "
        "kept (--set runtime.keep_checkpoints=true keeps them, in a new experiment). Run it with the earlier "
        f"held-out settings, or use another OUT; `weakrect eval {out / 'runs'}/ARM-seedN FRAMES --protocol P "
        "--stride N` scores one run's final model on other frames"
    )


def summarise(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per arm: the mean, min and max of each metric over seeds; the constant-depth baseline."""
    arms: dict[str, Any] = {}
    for arm in dict.fromkeys(r["arm"] for r in runs):
        mine = [r for r in runs if r["arm"] == arm]
        arms[arm] = {
            "seeds": [r["seed"] for r in mine],
            **{
                k: {
                    "mean": float(np.mean([r["metrics"][k] for r in mine])),
                    "min": float(np.min([r["metrics"][k] for r in mine])),
                    "max": float(np.max([r["metrics"][k] for r in mine])),
                }
                for k in METRICS
            },
            "steps_per_s": float(np.mean([r["steps_per_s"] for r in mine])),
            # held-out disparity against the truth's: right structure (1), flat (0) or inverted (< 0)
            "disparity_corr": float(np.mean([r["disparity_corr"] for r in mine]))
            if all(r.get("disparity_corr") is not None for r in mine)
            else None,
            # share of training pairs whose translation the pose network points the right way
            "translation_agree": _mean_motion(mine, "agree"),
            # 1: the pose network gives every pair the same direction, whatever its agreement
            "translation_concentration": _mean_motion(mine, "concentration"),
            # the pose network's translation against the pairs' sideways motion (the largest flow)
            "sideways_corr": _mean_motion(mine, "corr", "x"),
            # +1: swapping a pair's frames reverses the predicted translation; -1: the same in either order
            "translation_reversal": _mean_motion(mine, "reversal"),
        }
    constant = runs[0]["constant_depth"] if runs else {}
    verdict = {}
    if "raw" in arms and "rectified" in arms:
        raw, rect = arms["raw"]["abs_rel"], arms["rectified"]["abs_rel"]
        paired = {r["seed"]: r["metrics"]["abs_rel"] for r in runs if r["arm"] == "raw"}
        wins = [
            r["metrics"]["abs_rel"] < paired[r["seed"]] for r in runs if r["arm"] == "rectified" and r["seed"] in paired
        ]
        # the spread between seeds, of the arms with more than one (one seed has none: null)
        ranges = [
            a["abs_rel"]["max"] - a["abs_rel"]["min"] for a in (arms["raw"], arms["rectified"]) if len(a["seeds"]) > 1
        ]
        spread = max(ranges) if ranges else None
        verdict = {
            "rectified_beats_raw_every_seed": bool(wins) and all(wins),
            "gap_abs_rel": raw["mean"] - rect["mean"],
            "seed_spread_abs_rel": spread,
            "gap_exceeds_spread": None if spread is None else raw["mean"] - rect["mean"] > spread,
        }
    verdict["every_arm_beats_constant"] = bool(arms) and all(
        a["abs_rel"]["max"] < constant.get("abs_rel", math.inf) for a in arms.values()
    )
    # how alike the training pairs' own translation directions are (beside the arms' concentration)
    pairs_concentration = _mean_motion(list(runs), "target_concentration")
    return {"arms": arms, "constant_depth": constant, "verdict": verdict, "pairs_concentration": pairs_concentration}


def plot(results: dict[str, Any], path: Path) -> Path:
    """Held-out AbsRel over steps per arm (mean over seeds, min-max shaded) and the final table."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, (ax, tab) = plt.subplots(1, 2, figsize=(12.5, 4.5), dpi=100, gridspec_kw={"width_ratios": [3, 2.5]})
    colours = {"raw": "tab:red", "rectified": "tab:blue", "raw-arn": "tab:green"}
    for arm in results["summary"]["arms"]:
        curves = [r["curve"] for r in results["runs"] if r["arm"] == arm and r["curve"]["step"]]
        if not curves:
            continue
        n = min(len(c["step"]) for c in curves)
        steps = np.array(curves[0]["step"][:n])
        values = np.array([c["abs_rel"][:n] for c in curves])
        ax.plot(steps, values.mean(0), color=colours.get(arm), label=arm)
        ax.fill_between(steps, values.min(0), values.max(0), color=colours.get(arm), alpha=0.2)
    constant = results["summary"]["constant_depth"].get("abs_rel")
    if constant is not None:
        ax.axhline(constant, color="grey", linestyle="--", label="constant depth")
    ax.set_xlabel("training step")
    ax.set_ylabel("held-out AbsRel")
    ax.set_title("depth on held-out frames while training")
    ax.legend(fontsize=8)
    tab.axis("off")
    rows = [
        [
            arm,
            f"{a['abs_rel']['mean']:.4f}",
            f"{a['abs_rel']['min']:.4f}-{a['abs_rel']['max']:.4f}",
            f"{a['a1']['mean']:.3f}",
            "" if a.get("translation_agree") is None else f"{a['translation_agree']:.0%}",
            "" if a.get("translation_concentration") is None else f"{a['translation_concentration']:.2f}",
        ]
        for arm, a in results["summary"]["arms"].items()
    ]
    if constant is not None:
        rows.append(["constant", f"{constant:.4f}", "", f"{results['summary']['constant_depth']['a1']:.3f}", "", ""])
    # t agree: the share of training pairs whose translation the pose network points the right way;
    # t conc: how alike its directions are (1: the same for every pair)
    labels = ["arm", "AbsRel", "seeds' range", "a1", "t agree", "t conc"]
    widths = [0.18, 0.15, 0.27, 0.12, 0.14, 0.14]
    table = tab.table(cellText=rows, colLabels=labels, colWidths=widths, loc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1, 1.6)
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def _mean_motion(runs: list[dict[str, Any]], *keys: str) -> float | None:
    """Mean over runs of ``motion.translation[keys...]``; None where a run lacks it."""
    values = []
    for r in runs:
        value: Any = r.get("motion", {}).get("translation", {})
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        if value is None:
            return None
        values.append(value)
    return float(np.mean(values)) if values else None


def _motion_is_current(motion: dict[str, Any]) -> bool:
    """Whether a finished run's motion figures include every figure ``motion_agreement`` gives now."""
    translation = motion.get("translation", {})
    return "yaw_sideways_agreement" in motion.get("pairs", {}) and {"concentration", "reversal"} <= set(translation)


# the settings of the rendered walk, which a user's own --frames do not use (recorded as null)
RENDERED_ONLY = ("frames", "render_size", "rot_deg_per_frame", "trans_m_per_frame", "walk", "scene", "heldout_frames")
# how the held-out frames are scored: part of the held-out identity, not of what was trained
SCORING = ("protocol", "eval_stride")


def recorded_settings(s: ExperimentSettings, frames: str | Path | None) -> dict[str, Any]:
    """``s`` as ``results.json`` records it: with a user's ``frames``, the rendered walk's settings null."""
    values = json.loads(json.dumps(asdict(s)))
    if frames is not None:
        values.update(dict.fromkeys(RENDERED_ONLY))
    return values


def run_comparison(
    out: str | Path,
    settings: ExperimentSettings | None = None,
    frames: str | Path | None = None,
    eval_frames: str | Path | None = None,
    progress: Callable[..., None] | None = None,
    on_run: Callable[[int, int, str, int], None] | None = None,
    intrinsics: np.ndarray | None = None,
) -> dict[str, Any]:
    """The whole comparison (module docstring); returns what ``OUT/results.json`` holds.

    ``on_run(index, count, arm, seed)`` is called before each run still to do (index among them);
    finished runs are read back from
    ``OUT/results.json`` (those of any earlier experiment in OUT with the same training settings), so an
    interrupted experiment continues where it stopped and another arm or seed adds to it. ``runs``
    and the summary hold this call's arms and seeds; ``other_runs`` keeps the finished runs of the
    others, so that a call with fewer arms or seeds forgets none. ``heldout`` (and each run's) is what
    the scores were made on (``heldout_identity``); runs of this call scored otherwise are scored
    again, or the call is refused before any work where their curves cannot be (module docstring).
    ``intrinsics``: K of every sequence of ``frames`` (as ``preprocess --intrinsics``).
    """
    s = settings or ExperimentSettings()
    s.validate()
    if eval_frames is None and s.protocol != "7scenes":
        raise ConfigError("--protocol scores --eval frames; the rendered held-out walk's depth is read as 7scenes'")
    if intrinsics is not None and frames is None:
        raise ConfigError("--intrinsics applies to --frames; the rendered walk has its own")
    if eval_frames is not None:
        find_frames(eval_frames)  # InputError now, not after the datasets and 50 steps of training
    width, height = training_size(frame_sizes(frames, s, intrinsics), s)
    s = replace(s, width=width, height=height)  # recorded so: a rerun compares the size it trained at
    out = Path(out)
    for arm in s.arms:  # every arm's training settings (--set among them) checked before any work
        for seed in s.seeds:
            arm_config(s, arm, seed, out / "data" / ARMS[arm][0], _run_dir(out, arm, seed), False, False)
    previous = json.loads((out / "results.json").read_text()) if (out / "results.json").is_file() else {}

    # runs made with the same settings are kept, whatever arms and seeds that experiment had, and
    # however they were scored (the held-out identity decides that)
    def training_settings(values: dict[str, Any]) -> dict[str, Any]:
        # recorded before there was a choice of scene
        values = {"scene": "room", **values}
        dropped = {"arms", "seeds", *SCORING, *(RENDERED_ONLY if frames is not None else ())}
        return {k: v for k, v in values.items() if k not in dropped}

    recorded = recorded_settings(s, frames)
    same = training_settings(previous.get("settings", {})) == training_settings(recorded)
    legacy = _legacy_identity(previous)  # what runs recorded before held-out identities were scored on
    finished = [{"heldout": legacy, **r} for r in previous.get("runs", []) + previous.get("other_runs", [])]
    done = {(r["arm"], r["seed"]): r for r in finished} if same else {}
    plan = [(arm, seed) for seed in s.seeds for arm in s.arms]

    # how this call scores (the rendered held-out walk's files are known once it is rendered), and
    # the refusal, before any work, of runs scored otherwise whose curves cannot be scored again
    heldout = heldout_identity(out / "heldout" if eval_frames is None else eval_frames, s, out)
    curves, scored_on = {}, {}
    for key in plan:
        if key in done:
            curves[key], scored_on[key] = done[key]["curve"]["step"], done[key]["heldout"]
        else:
            points, scored_on[key] = _read_curve(_run_dir(out, *key))
            curves[key] = [c["step"] for c in points]
            scored_on[key] = scored_on[key] or (legacy if points else None)
    _refuse_unrescorable(out, curves, scored_on, heldout)
    without_truth = None
    reuse_flows = same and previous.get("flows") and not previous["flows"].get("skipped")
    if frames is not None and not reuse_flows:
        # poses without depth (KITTI odometry as shipped): the flow profile measures the matches
        without_truth = ground_truth_problem(frames, intrinsics)
        if without_truth is not None:
            log.info("the training frames' flow profile will measure their matches: %s", without_truth)

    out.mkdir(parents=True, exist_ok=True)
    data = prepare_data(out, s, frames, eval_frames, intrinsics)
    heldout = heldout_identity(data["eval"], s, out)
    flows = previous["flows"] if reuse_flows else flow_profile(data["frames"], s.every, intrinsics, without_truth)
    todo = [key for key in plan if key not in done]
    # finished runs of other arms or seeds with these settings: kept, outside this run's summary, each
    # with what it was scored on
    others = [run for key, run in done.items() if key not in plan]
    runs = []
    for arm, seed in plan:
        if (arm, seed) not in done:
            if on_run is not None:
                on_run(todo.index((arm, seed)), len(todo), arm, seed)
            points, stored = _read_curve(_run_dir(out, arm, seed))
            if points and stored is None and legacy is not None:  # a curve recorded before identities were
                _write_curve(_run_dir(out, arm, seed), points, legacy)
            done[(arm, seed)] = run_one(out, arm, seed, data, s, progress, heldout)
        elif heldout_changes(done[(arm, seed)]["heldout"], heldout, out):
            done[(arm, seed)] = _rescore(out, done[(arm, seed)], data, s, heldout)
        else:  # scored on these frames (as far as its record tells): recorded with their whole identity
            done[(arm, seed)] = {**done[(arm, seed)], "heldout": heldout}
        if not _motion_is_current(done[(arm, seed)].get("motion", {})):
            # finished before these figures existed
            model = _run_dir(out, arm, seed) / MODEL
            if model.is_file():
                done[(arm, seed)]["motion"] = motion_agreement(model, str(data[ARMS[arm][0]]))
        runs.append(done[(arm, seed)])
        results = {
            "settings": recorded,
            "data": {k: str(v) for k, v in data.items()},
            "intrinsics": None if intrinsics is None else np.asarray(intrinsics).tolist(),
            "heldout": heldout,
            "flows": flows,
            "runs": runs,
            "other_runs": others,
            "summary": summarise(runs),
        }
        atomic.write_json(out / "results.json", results)
    plot(results, out / "results.png")
    return results
