"""Training recipes, precision and encoder initialisation: the settings that decide what a run is."""

from __future__ import annotations

import json
import time

import pytest
import torch

from weakrect import hardware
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
    # the depth decoders upsample as each reference's: SC-SfMLearner nearest, sc_depth_pl bilinear
    assert (pairs.model.upsample, arn.model.upsample) == ("nearest", "bilinear")
    # both references augment by flip and zoom only; weakrect adds colour jitter, its one deliberate
    # difference in the data (small datasets overfit without it: README)
    assert pairs.data.augment and arn.data.augment and pairs.data.colour_jitter == arn.data.colour_jitter == 0.2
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
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2", "avx512f"}))
    assert precision.resolve_precision("auto", cpu) == "fp32"
    for flag in ("amx_bf16", "avx512_bf16"):
        monkeypatch.setattr(hardware, "cpu_flags", lambda flag=flag: frozenset({"avx2", flag}))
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
    import hashlib

    monkeypatch.setattr(pretrained, "IMAGENET_SHA256_PREFIX", hashlib.sha256(path.read_bytes()).hexdigest()[:8])
    weights, what = pretrained.encoder_weights("imagenet")
    assert what.startswith("imagenet") and torch.equal(weights["conv1.weight"], state["conv1.weight"])


def test_the_encoders_take_the_normalised_images_as_they_are(tmp_path):
    """The data pipeline normalises the images ((x - 0.45) / 0.225); the encoders feed them to conv1
    unchanged, as both references' encoders do (they used to normalise them a second time). A network
    trained that way is still scored as it was trained, and its training cannot be resumed."""
    import numpy as np

    from weakrect.config import to_dict
    from weakrect.errors import ConfigError
    from weakrect.train.config import build_config
    from weakrect.train.data import normalize
    from weakrect.train.evaluate import DepthPredictor, load_model
    from weakrect.train.networks import DispResNet
    from weakrect.train.trainer import INPUT_NORMALISATION, SCDepth, _check_resumable

    torch.manual_seed(0)
    model = SCDepth(False).eval()
    seen = {}
    for name, net in (("depth", model.depth_net), ("pose", model.pose_net)):
        net.encoder.conv1.register_forward_hook(lambda m, args, out, name=name: seen.__setitem__(name, args[0]))
    x0, x1 = normalize(torch.rand(1, 3, 48, 64)), normalize(torch.rand(1, 3, 48, 64))
    with torch.no_grad():
        model.depth_net(x0)
        model.pose_net(x0, x1)
    assert torch.equal(seen["depth"], x0) and torch.equal(seen["pose"], torch.cat([x0, x1], 1))

    rgb = (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8)
    weights = model.state_dict()
    about = {"step": 3, "config": to_dict(build_config(datasets=["d"], out="r")), "size": [64, 48], "weights": weights}
    image = normalize(torch.from_numpy(rgb.astype(np.float32).transpose(2, 0, 1) / 255.0)[None])
    depths = {}
    for kind, recorded in (("now", INPUT_NORMALISATION), ("twice", {"mean": 0.45, "std": 0.225}), ("before", None)):
        ckpt = dict(about, **({"input": recorded} if recorded else {}))
        torch.save(ckpt, tmp_path / f"{kind}.pt")
        depths[kind] = DepthPredictor(tmp_path / f"{kind}.pt")(rgb)
        net = load_model(tmp_path / f"{kind}.pt")[0]
        assert net.depth_net.encoder.renormalise == net.pose_net.encoder.renormalise == (kind == "twice")
    twice = DispResNet().eval()
    twice.load_state_dict({k[len("depth_net.") :]: v for k, v in weights.items() if k.startswith("depth_net.")})
    twice.encoder.renormalise = True
    with torch.no_grad():
        expected = twice.depth(image)[0, 0].numpy()
    np.testing.assert_allclose(depths["twice"], expected, rtol=1e-5)
    # a network of before the normalisation moved into the data pipeline took [0, 1] and normalised
    # once, inside: today's network on normalised images
    np.testing.assert_array_equal(depths["before"], depths["now"])
    assert np.abs(depths["twice"] - depths["now"]).max() > 1e-3 * np.abs(depths["now"]).max()

    with pytest.raises(ConfigError, match="normalised their input a second time"):
        _check_resumable({"input": {"mean": 0.45, "std": 0.225}, "config": {}}, None, [])


def test_the_decoders_upsampling_is_a_setting_its_checkpoint_keeps(tmp_path):
    """sc-v2-arn's depth decoder upsamples bilinearly (sc_depth_pl's DepthNet), sc-pairs' by nearest
    neighbour (SC-SfMLearner's DispResNet); eval rebuilds a run's decoder as it was trained."""
    import numpy as np

    from weakrect.config import to_dict
    from weakrect.train.config import build_config
    from weakrect.train.evaluate import DepthPredictor
    from weakrect.train.networks import DispResNet
    from weakrect.train.trainer import INPUT_NORMALISATION, SCDepth

    torch.manual_seed(0)
    x = torch.randn(1, 3, 40, 56)
    nearest, bilinear = DispResNet("nearest").eval(), DispResNet("bilinear").eval()
    bilinear.load_state_dict(nearest.state_dict())
    with torch.no_grad():
        a, b = nearest.depth(x), bilinear.depth(x)
    assert a.shape == b.shape == (1, 1, 40, 56) and (a - b).abs().max() > 1e-4
    with pytest.raises(ValueError):
        DispResNet("bicubic")
    rgb = (np.random.default_rng(1).random((40, 56, 3)) * 255).astype(np.uint8)
    depths = []
    for mode in ("nearest", "bilinear"):
        config = to_dict(build_config(datasets=["d"], out="r", upsample=mode))
        model = SCDepth.from_config(build_config(datasets=["d"], out="r", upsample=mode).model)
        assert model.depth_net.decoder.upsample == mode
        model.depth_net.load_state_dict(nearest.state_dict())
        ckpt = {"step": 1, "config": config, "size": [56, 40], "input": INPUT_NORMALISATION}
        torch.save({**ckpt, "weights": model.state_dict()}, tmp_path / f"{mode}.pt")
        depths.append(DepthPredictor(tmp_path / f"{mode}.pt")(rgb))
    assert np.abs(depths[0] - depths[1]).max() > 1e-4


class _Server:
    """A local HTTP server in a thread, serving ``body`` at every path; ``announce`` overrides the
    Content-Length it sends (a transfer cut short), ``stall`` makes it accept and never answer."""

    def __init__(self, body=b"", announce=None, stall=False):
        import http.server
        import socket
        import threading

        if stall:
            self._sock = socket.socket()
            self._sock.bind(("127.0.0.1", 0))
            self._sock.listen(1)
            self.port, self._server = self._sock.getsockname()[1], None
            return

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Length", str(announce if announce is not None else len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args):
                pass

        self._server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self._server.server_address[1]
        threading.Thread(target=self._server.serve_forever, daemon=True).start()

    def url(self, name="resnet18-00000000.pth"):
        return f"http://127.0.0.1:{self.port}/{name}"

    def close(self):
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        else:
            self._sock.close()


def test_fetch_creates_the_folder_checks_the_hash_and_never_leaves_a_partial_file(tmp_path):
    import hashlib

    from weakrect.errors import WeakrectError

    body = bytes(range(256)) * 12_000  # 3 MB, several read chunks
    digest = hashlib.sha256(body).hexdigest()
    server = _Server(body)
    try:
        good = tmp_path / "hub" / "checkpoints" / "w.pth"  # neither folder exists yet
        pretrained.fetch_file(server.url(), good, digest[:8])
        assert good.read_bytes() == body
        bad = tmp_path / "other" / "w.pth"
        with pytest.raises(WeakrectError, match="SHA-256"):
            pretrained.fetch_file(server.url(), bad, "0" * 8 if not digest.startswith("0" * 8) else "1" * 8)
        assert list(bad.parent.iterdir()) == []
    finally:
        server.close()
    cut = _Server(body[:1000], announce=len(body))  # the connection closes before the announced length
    try:
        with pytest.raises(WeakrectError, match="fetching"):
            pretrained.fetch_file(cut.url(), tmp_path / "cut" / "w.pth")
        assert list((tmp_path / "cut").iterdir()) == []
    finally:
        cut.close()


def test_fetch_from_a_server_that_never_answers_fails_within_its_timeout(tmp_path):
    from weakrect.errors import WeakrectError

    server = _Server(stall=True)
    t0 = time.monotonic()
    try:
        with pytest.raises(WeakrectError, match="timed out"):
            pretrained.fetch_file(server.url(), tmp_path / "w.pth", timeout=0.5)
    finally:
        server.close()
    assert time.monotonic() - t0 < 5
    assert list(tmp_path.iterdir()) == []


def test_imagenet_weights_are_fetched_into_a_fresh_hub_cache(tmp_path, monkeypatch):
    """Online with no hub cache yet (a fresh machine has no $TORCH_HOME/hub/checkpoints): the weights
    are fetched into it, hash-checked, and loaded; the next call reads the cache without fetching."""
    import hashlib
    import io

    from weakrect.train.resnet import ResNet18Encoder

    state = {k: torch.full_like(v, 0.25) for k, v in ResNet18Encoder().state_dict().items()}
    state["fc.weight"] = torch.zeros(1000, 512)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    body = buffer.getvalue()
    prefix = hashlib.sha256(body).hexdigest()[:8]
    server = _Server(body)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setattr(pretrained, "IMAGENET_URL", server.url(f"resnet18-{prefix}.pth"))
    monkeypatch.setattr(pretrained, "IMAGENET_SHA256_PREFIX", prefix)
    try:
        weights, what = pretrained.encoder_weights("auto")
    finally:
        server.close()
    assert what.startswith("imagenet") and torch.equal(weights["layer4.1.bn2.weight"], state["layer4.1.bn2.weight"])
    assert pretrained.imagenet_cache_path().read_bytes() == body
    weights, what = pretrained.encoder_weights("imagenet")  # the server is gone: read from the cache
    assert torch.equal(weights["conv1.weight"], state["conv1.weight"])
    # a cached file cut short (a power cut before the rename was flushed) is fetched again
    cached = pretrained.imagenet_cache_path()
    cached.write_bytes(body[: len(body) // 2])
    server = _Server(body)
    monkeypatch.setattr(pretrained, "IMAGENET_URL", server.url(f"resnet18-{prefix}.pth"))
    try:
        weights, what = pretrained.encoder_weights("auto")
    finally:
        server.close()
    assert what.startswith("imagenet") and cached.read_bytes() == body


def test_a_hub_cache_that_cannot_be_made_is_a_typed_error_and_auto_falls_back(tmp_path, monkeypatch, caplog):
    from weakrect.errors import WeakrectError

    (tmp_path / "file").write_text("not a folder")
    server = _Server(b"x" * 100)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "file" / "torch"))  # below a file: cannot be made
    monkeypatch.setattr(pretrained, "IMAGENET_URL", server.url())
    try:
        with pytest.raises(WeakrectError, match="fetching .* failed"):
            pretrained.fetch_file(server.url(), pretrained.imagenet_cache_path())
        weights, what = pretrained.encoder_weights("auto")
    finally:
        server.close()
    assert weights is None and what.startswith("none") and "random initialisation" in caplog.text
