"""The shard Dataset: lazy HDF5 handles, identical samples with 0 or 2 workers (fork and spawn),
the train/val split."""

import multiprocessing
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from weakrect import open_dataset
from weakrect.cli import main
from weakrect.dataset.reader import list_pairs
from weakrect.dataset.split import split_pairs, validation_sequences
from weakrect.errors import InputError
from weakrect.train.data import Augmentation, PairDataset, make_loader, normalize
from weakrect.train.synthdata import synthetic_pair_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_pair_dataset(tmp_path_factory.mktemp("synth"), num_frames=32, width=64, height=48, gap=4)


def _batches(ds, workers, method=None, start=0, stop=12):
    return list(make_loader(ds, 4, start, stop, workers, method))


def _assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert set(x) == set(y)
        for k in x:
            assert torch.equal(x[k], y[k]), k


def test_samples_hold_the_pair_and_its_K(dataset):
    refs = list_pairs([dataset["dataset"]])
    assert len(refs) == dataset["num_pairs"] >= 8 and refs[0].sequence == "synthetic"
    ds = PairDataset(refs, shuffle=False)
    s = ds[0]
    assert s["img0"].shape == (3, 48, 64) and s["img0"].dtype == torch.float32
    # normalised as the references' data pipelines do: (x / 255 - 0.45) / 0.225, in [-2, 2.44]
    raw = ds.read(s["index"])
    for i in (0, 1):
        expected = normalize(torch.from_numpy(raw[f"image{i}"]).permute(2, 0, 1).float() / 255.0)
        assert torch.allclose(s[f"img{i}"], expected, atol=1e-5)
    assert float(s["img0"].min()) >= -2 and float(s["img0"].max()) <= 0.55 / 0.225 + 1e-5
    assert float(s["img0"].min()) < 0  # not [0, 1] any more
    assert np.allclose(s["K"].numpy(), dataset["K"], atol=1e-4)
    # resizing scales K with the pixel-centre convention
    half = PairDataset(refs, size=(32, 24), shuffle=False)[0]
    assert half["img0"].shape == (3, 24, 32)
    assert float(half["K"][0, 0]) == pytest.approx(dataset["K"][0, 0] / 2, rel=1e-5)
    assert float(half["K"][0, 2]) == pytest.approx((dataset["K"][0, 2] + 0.5) / 2 - 0.5, rel=1e-5)
    for size in ((0, 0), (32, -1), (32,)):
        with pytest.raises(InputError, match="width, height"):
            PairDataset(refs, size=size)


def test_positions_cover_each_epoch_once_and_reshuffle(dataset):
    ds = PairDataset(list_pairs([dataset["dataset"]]), augment=None, seed=3, shuffle=True)
    n = len(ds)
    epoch0 = [ds.item_at(p) for p in range(n)]
    epoch1 = [ds.item_at(p) for p in range(n, 2 * n)]
    assert sorted(epoch0) == sorted(epoch1) == list(range(n))
    assert epoch0 != epoch1


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_two_workers_give_the_samples_of_zero_workers(dataset, method):
    if method not in multiprocessing.get_all_start_methods():
        pytest.skip(f"no {method} here")
    ds = PairDataset(list_pairs([dataset["dataset"]]), augment=Augmentation(), seed=1)
    ds[0]  # the parent holds an open handle when the workers start
    serial = _batches(ds, 0)
    # starting part-way (as a resumed run does) continues the same stream
    _assert_same(serial[1:], _batches(ds, 2, method, start=4))


def test_indexing_is_one_epoch_and_iteration_ends(dataset):
    """A Dataset indexes its epoch only: Python's iteration over it (by index until IndexError) ends
    after every pair once, negative indices count from the end, and the next epoch is set_epoch's or
    the stream's (``at``), not an index past the end."""
    ds = PairDataset(list_pairs([dataset["dataset"]]), augment=Augmentation(), seed=2, shuffle=True)
    n = len(ds)
    samples = list(ds)  # ended: an index past the end is an IndexError
    assert len(samples) == n and sorted(s["index"] for s in samples) == list(range(n))
    for bad in (n, -n - 1):
        with pytest.raises(IndexError):
            ds[bad]
    assert torch.equal(ds[-1]["img0"], ds[n - 1]["img0"])  # augmented as its position, n - 1
    assert torch.equal(ds.at(n - 1)["img0"], ds[n - 1]["img0"])
    second = ds.at(n)  # the stream's next epoch
    ds.set_epoch(1)
    assert second["index"] == ds[0]["index"] and torch.equal(second["img0"], ds[0]["img0"])
    with pytest.raises(IndexError):
        ds.at(-1)


def test_augmentation_changes_samples_deterministically(dataset):
    refs = list_pairs([dataset["dataset"]])
    plain = PairDataset(refs, augment=None)[5]
    a = PairDataset(refs, augment=Augmentation(), seed=0)
    s1, s2 = a[5], a[5]
    assert torch.equal(s1["img0"], s2["img0"]) and torch.equal(s1["K"], s2["K"])
    assert s1["index"] == plain["index"]
    assert not torch.equal(s1["img0"], plain["img0"])


def test_split_is_by_sequence_name_and_stable():
    names = [f"seq{i}" for i in range(10)]
    val = validation_sequences(names, 0.2)
    assert len(val) == 2 and val == validation_sequences(list(reversed(names)), 0.2)
    assert validation_sequences(names, 0.0) == set()
    assert validation_sequences(["only"], 0.5) == set()  # never every sequence
    assert len(validation_sequences(["a", "b"], 0.01)) == 1
    from weakrect.dataset.reader import PairRef

    refs = [PairRef("s.h5", f"pairs/{i}", names[i % 10]) for i in range(30)]
    train, held = split_pairs(refs, 0.2)
    assert len(held) == 6 and {r.sequence for r in held} == val and not {r.sequence for r in train} & val


def test_a_dataset_without_pairs_is_bad_input_for_every_command(small_synthetic, tmp_path):
    """A preprocess run that kept no pair (here one key frame: nothing to pair) writes a valid, empty
    dataset and says so (exit 2: its input forms no pair); train, eval --pairs, export and inspect
    --sheet refuse that dataset as bad input (exit 2)."""
    seq = tmp_path / "seq"
    seq.mkdir()
    for name in ("frame-000000.color.png", "camera-intrinsics.txt"):
        shutil.copy(small_synthetic["dir"] / name, seq / name)
    runner = CliRunner()
    result = runner.invoke(main, ["preprocess", str(seq), str(tmp_path / "ds"), "--jobs", "1"])
    assert result.exit_code == 2 and "no candidate pairs" in result.output, result.output
    assert len(open_dataset(tmp_path / "ds")) == 0
    with pytest.raises(InputError, match="no pairs"):
        PairDataset([])
    for args in (
        ["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--steps", "1"],
        ["export", str(tmp_path / "ds"), str(tmp_path / "export")],
        ["inspect", str(tmp_path / "ds"), "--sheet", str(tmp_path / "sheet.png")],
    ):
        result = runner.invoke(main, args)
        assert result.exit_code == 2 and "no pairs" in result.output, (args, result.output)


def test_the_loader_starts_no_more_workers_than_cores_and_gives_the_same_batches(dataset, recwarn):
    """``runtime.num_workers`` 4 (the default) on 2 cores started 4 processes, and torch warned about
    them twice; the loader now takes at most the cores this process may use, and the samples do not
    depend on how many there are."""
    import warnings

    from weakrect.hardware import usable_cores

    refs = list_pairs([dataset["dataset"]])
    ds = PairDataset(refs, shuffle=True, seed=3)
    cores = usable_cores()
    loader = make_loader(ds, 4, 0, 12, 64)
    assert loader.num_workers == min(64, cores)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "worker processes ... suggested max" would fail here
        many = list(loader)
    _assert_same(many, _batches(ds, 0))


def test_datasets_stored_at_different_sizes_need_a_size(dataset, tmp_path):
    """The CLI refuses to train datasets stored at different sizes without --width/--height; the API's
    PairDataset resized every pair to the first one's size without a word, stretching the others."""
    other = synthetic_pair_dataset(tmp_path, num_frames=32, width=96, height=72, gap=4)
    paths = [dataset["dataset"], other["dataset"]]
    with pytest.raises(InputError, match=r"store their pairs at different sizes \(64x48: .*; 96x72: .*\)"):
        PairDataset(paths)
    both = PairDataset(paths, size=(64, 48))
    assert len(both) == dataset["num_pairs"] + other["num_pairs"] and both[len(both) - 1]["img0"].shape == (3, 48, 64)
    assert PairDataset([other["dataset"]]).size == (96, 72)
