"""Why the raw arm of ``weakrect experiment`` learns a depth worse than a constant one: the walk.

    python bench/walks.py OUT [--arms raw,rectified] [--seeds 0] [--variants handheld,mirrored,short,both,...]

Runs the experiment's comparison (its defaults otherwise) on versions of the rendered walk,
each into ``OUT/<variant>``:

* ``handheld``: the default walk. Its camera mostly circles a point in front of it: over frame
  pairs 10 apart, ``synthetic.yaw_sideways_agreement`` is -0.57 (+1: every pair pans the way it
  moves sideways, -1: every pair turns against it);
* ``mirrored``: the same walk with every step's sideways motion reversed
  (``synthetic.mirror_sideways``): the same rotations, step lengths and scene, +0.59;
* ``short``: the default walk with shorter pairs (``--every 3 --k 3``: 3 to 9 frames apart instead
  of 5 to 25), so each pair turns less;
* ``both``: the walk and its mirror as two sequences (the 7-Scenes excerpt: +0.29);
* ``turn0.20``, ``turn0.10``: the default walk's path with 0.20 and 0.10 deg of rotation a frame
  instead of 0.35 (``--rot-deg-per-frame``), the same 1 cm of translation: less of the raw pairs'
  flow comes from rotation;
* ``move0.02``: the default walk with 2 cm of translation a frame instead of 1 (``--trans-m-per-frame``),
  the same rotation: twice the depth parallax.
* ``cluttered``: the default walk in ``--scene cluttered``: furniture 0.4-0.7 m from every side of
  where the camera goes (1 m or more in the room): about five times the depth parallax, the same
  rotation.

For each run it prints the held-out AbsRel against a constant depth's, the held-out disparity's
correlation with the truth (right structure, flat or inverted), the depth's spread, the yaw the pose
network reproduces, its translation's concentration (1: the same direction for every pair; the
pairs' own beside it), correlation with the pairs' sideways (x) and vertical (y) motion and
reversal (+1 when swapping a pair's frames reverses the predicted translation),
``yaw_sideways_agreement`` of the trained-on dataset's estimated poses, and the training frames'
depth parallax and rotational flow over it (the experiment's ``flows``).
Writes ``OUT/walks.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from weakrect.io import atomic
from weakrect.train.experiment import ExperimentSettings, run_comparison

VARIANTS = {
    "handheld": {},
    "mirrored": {"walk": "mirrored"},
    "short": {"every": 3, "k": 3},
    "both": {"walk": "both"},
    # the default walk turning less for the same translation (0.35 deg a frame by default): is the
    # raw arm's failure the share of the flow that rotation makes, as the paper has it?
    "turn0.20": {"rot_deg_per_frame": 0.20},
    "turn0.10": {"rot_deg_per_frame": 0.10},
    # the default walk moving twice as far a frame: twice the depth parallax for the same rotation
    "move0.02": {"trans_m_per_frame": 0.02},
    # the default walk in a cluttered room: a piece of furniture beside every side of where the camera
    # goes, 0.4 m or more from it, so the depth varies more than in the real excerpt
    "cluttered": {"scene": "cluttered"},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--arms", default="raw,rectified")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args(argv)
    arms = tuple(args.arms.split(","))
    seeds = tuple(int(s) for s in args.seeds.split(","))
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    rows = []
    for variant in variants:
        settings = ExperimentSettings(arms=arms, seeds=seeds, **VARIANTS[variant])
        print(f"{variant}: {settings.walk} walk, every {settings.every}, k {settings.k}", flush=True)
        results = run_comparison(
            args.out / variant,
            settings,
            on_run=lambda i, n, arm, seed: print(f"  run {i + 1}/{n}: {arm}, seed {seed}", flush=True),
        )
        for r in results["runs"]:
            motion = r["motion"]
            rows.append(
                {
                    "variant": variant,
                    "arm": r["arm"],
                    "seed": r["seed"],
                    "rot_deg_per_frame": settings.rot_deg_per_frame,
                    "trans_m_per_frame": settings.trans_m_per_frame,
                    # the training frames' flow (weakrect stats): rotation against the depth parallax
                    "depth_parallax_px": results["flows"]["depth_parallax_px"],
                    "rotation_over_parallax": results["flows"]["rotation_over_parallax"],
                    "num_pairs": motion["num_pairs"],
                    "yaw_sideways_agreement": motion["pairs"]["yaw_sideways_agreement"],
                    "abs_rel": r["metrics"]["abs_rel"],
                    "constant_abs_rel": r["constant_depth"]["abs_rel"],
                    "disparity_corr": r["disparity_corr"],
                    "depth_spread": motion["depth"]["spread"],
                    "yaw_gain": motion["pose_rotation"]["y"]["gain"],
                    "translation_agree": motion["translation"]["agree"],
                    # 1: the same direction for every pair (the pairs' own beside it)
                    "translation_concentration": motion["translation"]["concentration"],
                    "pairs_concentration": motion["translation"]["target_concentration"],
                    "sideways_corr": motion["translation"]["corr"]["x"],
                    "vertical_corr": motion["translation"]["corr"]["y"],
                    # +1: the frames swapped, the predicted translation reverses; -1: it does not
                    "translation_reversal": motion["translation"]["reversal"],
                }
            )
    print()
    head = [
        "variant",
        "arm",
        "seed",
        "deg/frame",
        "m/frame",
        "parallax px",
        "rot/parallax",
        "pairs",
        "turn/side",
        "AbsRel",
        "constant",
        "disp corr",
        "spread",
        "yaw gain",
    ]
    head += ["t conc (pairs)", "t corr x", "t corr y", "t rev"]
    print(" | ".join(head))

    def fmt(v: float | None, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    for row in rows:
        print(
            " | ".join(
                [
                    row["variant"],
                    row["arm"],
                    str(row["seed"]),
                    f"{row['rot_deg_per_frame']:.2f}",
                    f"{row['trans_m_per_frame']:.3f}",
                    fmt(row["depth_parallax_px"], ".2f"),
                    fmt(row["rotation_over_parallax"], ".1f"),
                    str(row["num_pairs"]),
                    fmt(row["yaw_sideways_agreement"], "+.2f"),
                    f"{row['abs_rel']:.4f}",
                    f"{row['constant_abs_rel']:.4f}",
                    fmt(row["disparity_corr"], "+.3f"),
                    f"{row['depth_spread']:.3f}",
                    fmt(row["yaw_gain"], ".2f"),
                    f"{row['translation_concentration']:.2f} ({row['pairs_concentration']:.2f})",
                    fmt(row["sideways_corr"], "+.2f"),
                    fmt(row["vertical_corr"], "+.2f"),
                    fmt(row["translation_reversal"], "+.2f"),
                ]
            )
        )
    atomic.write_json(args.out / "walks.json", rows)
    print(f"wrote {args.out / 'walks.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
