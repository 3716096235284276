"""Training recipes, precision and encoder initialisation: the settings that decide what a run is."""

from __future__ import annotations

import json
import time

import pytest
import torch

from weakrect.config import load_preset
from weakrect.errors import InputError
from weakrect.train import precision, pretrained
from weakrect.train.config import ARN_RECIPE, PAIR_RECIPE, recipe_for, recipes, resolve_train_config


def _dataset(tmp_path, name, rectify):
    folder = tmp_path / name
    folder.mkdir()
    (folder / "manifest.json").write_text(json.dumps({"config": {"rectify": {"rectify": rectify}}}))
    return str(folder)


def test_recipes_resolve_to_the_references_settings():
    assert {PAIR_RECIPE, ARN_RECIPE} <= set(recipes())
    pairs = resolve_train_config(PAIR_RECIPE, {"datasets": ["d"], "out": "o"})
    assert (pairs.data.batch_size, pairs.optim.epochs, pairs.model.arn, pairs.loss.ssim_window) == (16, 50, False, 3)
    assert (pairs.loss.geometry_weight, pairs.loss.smooth_weight, pairs.model.pretrained) == (0.5, 0.1, "auto")
    arn = resolve_train_config(ARN_RECIPE, {"datasets": ["d"], "out": "o"})
    assert arn.model.arn and arn.loss.ssim_window == 7 and arn.loss.min_optimize and arn.optim.steps == 100000
    # the one deviation from sc_depth_pl (tests/train/test_train_stability.py): a detached triplet reference
    assert arn.loss.rot_triplet_detach and not pairs.loss.rot_triplet_detach
    assert (arn.loss.rot_triplet_margin, arn.loss.rot_triplet_weight, arn.loss.rot_consistency_weight) == (
        0.05,
        0.5,
        0.1,
    )
    for name in recipes():  # every value a recipe sets is what the config holds
        config = resolve_train_config(name, {"datasets": ["d"], "out": "o"})
        for section, values in load_preset("weakrect.train", name).items():
            for key, value in values.items():
                assert getattr(getattr(config, section), key) == value, (name, section, key)


def test_auto_picks_the_arn_recipe_for_raw_datasets_only(tmp_path):
    raw, rect = _dataset(tmp_path, "raw", False), _dataset(tmp_path, "rect", True)
    assert recipe_for([raw]) == ARN_RECIPE
    assert recipe_for([rect]) == recipe_for([raw, rect]) == PAIR_RECIPE
    assert resolve_train_config("auto", {"datasets": [raw], "out": "o"}).model.arn


def test_a_later_run_length_replaces_the_recipes():
    cfg = resolve_train_config(PAIR_RECIPE, {"datasets": ["d"], "out": "o"}, {"optim": {"steps": 30}})
    assert cfg.optim.steps == 30 and cfg.optim.epochs is None
    cfg = resolve_train_config(ARN_RECIPE, {"datasets": ["d"], "out": "o"}, {}, {"optim": {"epochs": 2}})
    assert cfg.optim.epochs == 2 and cfg.optim.steps is None


def test_precision_auto_follows_the_hardware(monkeypatch):
    cpu = torch.device("cpu")
    assert precision.resolve_precision("fp32", cpu) == "fp32" and precision.resolve_precision("bf16", cpu) == "bf16"
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    assert precision.resolve_precision("auto", cpu) == "fp32"
    for flag in ("amx_bf16", "avx512_bf16"):
        monkeypatch.setattr(precision, "cpu_flags", lambda flag=flag: frozenset({"avx2", flag}))
        assert precision.resolve_precision("auto", cpu) == "bf16"
    with precision.autocast(cpu, "bf16"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
    with precision.autocast(cpu, "fp32"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_imagenet_offline_fails_fast_and_auto_falls_back_saying_so(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # an empty hub cache
    monkeypatch.setattr(pretrained, "IMAGENET_URL", "https://weakrect-offline.invalid/resnet18-f37072fd.pth")
    t0 = time.monotonic()
    with pytest.raises(InputError, match="--pretrained imagenet: the weights are not in the torch hub cache"):
        pretrained.encoder_weights("imagenet")
    weights, what = pretrained.encoder_weights("auto")
    assert time.monotonic() - t0 < 2 * pretrained.CONNECT_TIMEOUT_S + 5
    assert weights is None and what.startswith("none") and "random initialisation" in caplog.text
    assert pretrained.encoder_weights("none") == (None, "none")


def test_imagenet_weights_come_from_the_hub_cache(tmp_path, monkeypatch):
    from weakrect.train.resnet import ResNet18Encoder

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    path = pretrained.imagenet_cache_path()
    path.parent.mkdir(parents=True)
    state = {k: torch.full_like(v, 0.5) for k, v in ResNet18Encoder().state_dict().items()}
    state["fc.weight"] = torch.zeros(1000, 512)  # a torchvision classifier's extra keys are ignored
    torch.save(state, path)
    weights, what = pretrained.encoder_weights("imagenet")
    assert what.startswith("imagenet") and torch.equal(weights["conv1.weight"], state["conv1.weight"])
