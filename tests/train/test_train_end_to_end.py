"""End to end: a short training on weakly rectified pairs made by the real pipeline learns depth
that beats a constant prediction on held-out frames of another walk through the scene (exact
depth), deterministically (one seed, one thread, fp32).

Measured with this setup (held-out AbsRel every 20 steps, constant depth 0.2238): 0.2248, 0.2231,
0.2224, 0.2235, 0.2157, 0.2191, 0.2102, 0.2118, 0.2086, 0.2137, 0.2207 at steps 20-220: below the
constant from step 100 on, by 2-7 %; random initialisation learns slowly and noisily, so the test
asks for what such a run gives, a better score than the constant, not a margin."""

import pytest

from weakrect import synthetic
from weakrect.train.evaluate import evaluate
from weakrect.train.synthdata import synthetic_pair_dataset
from weakrect.train.trainer import build_config, train

W, H = 64, 48
STEPS = 160


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("end_to_end")
    data = synthetic_pair_dataset(
        root, num_frames=48, width=W, height=H, gap=4, k=2, trans_m_per_frame=0.02, render_size=(256, 192)
    )
    heldout = root / "heldout"  # another walk through the room, never trained on
    walk = synthetic.handheld_trajectory(24, seed=7)
    synthetic.render_sequence(heldout, 24, 128, 96, seed=0, every=2, trajectory=walk)
    return root, data, heldout


def test_training_on_rectified_pairs_beats_constant_depth_on_held_out_frames(scene):
    root, data, heldout = scene
    cfg = build_config(
        {
            "datasets": [str(data["dataset"])],
            "out": str(root / "run"),
            "batch_size": 4,
            "width": W,
            "height": H,
            "steps": STEPS,
            "seed": 0,
            "pretrained": "none",
            "precision": "fp32",
            "threads": 1,
            "num_workers": 0,
            "progress": False,
        }
    )
    assert not cfg.model.arn and cfg.loss.ssim_window == 3  # SC-SfMLearner's pair recipe
    train(cfg)
    scores = evaluate(root / "run", heldout, precision="fp32")
    constant = scores["constant_depth"]["abs_rel"]
    assert scores["num_images"] == 12 and scores["step"] == STEPS
    assert scores["abs_rel"] < constant, (scores["abs_rel"], constant)
