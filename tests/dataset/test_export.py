"""`weakrect export --format sc-depth`, read back the way SC-SfMLearner's PairFolder reads it."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from weakrect.cli import main
from weakrect.cli.dataset import export_command
from weakrect.dataset import manifest as manifest_io
from weakrect.dataset import shards
from weakrect.dataset.export import export, folder_name
from weakrect.errors import ConfigError, InputError, WeakrectError

SEQUENCES = {"kitchen/seq-01": 4, "kitchen/seq-02": 3, "office seq": 5}


def _image(seed, h=48, w=64):
    """A smooth image (JPEG keeps it to within a few grey levels) that identifies its seed."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    channels = [
        127 + 60 * np.sin(xx / (5 + 3 * rng.random()) + 6 * rng.random()) * np.cos(yy / (7 + 3 * rng.random()))
        for _ in range(3)
    ]
    return np.stack(channels, -1).astype(np.uint8)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three sequences in two shards; every pair has its own K and images."""
    root = tmp_path_factory.mktemp("export_src")
    entries, expected, k = [], {}, 0
    for shard_index, names in enumerate((["kitchen/seq-01", "kitchen/seq-02"], ["office seq"])):
        records = []
        for name in names:
            for i in range(SEQUENCES[name]):
                K = np.array([[100.0 + k, 0, 31.5 + 0.1 * k], [0, 101.0 + k, 23.5], [0, 0, 1]])
                rec = shards.PairRecord(
                    image0=_image(2 * k),
                    image1=_image(2 * k + 1),
                    K=K,
                    R=np.eye(3),
                    t=np.array([1.0, 0, 0]),
                    R0=np.eye(3),
                    R1=np.eye(3),
                    sequence=name,
                    frame0=f"{i}.jpg",
                    frame1=f"{i + 1}.jpg",
                    num_inliers=50,
                )
                records.append(rec)
                expected.setdefault(name, []).append(rec)
                k += 1
        path = f"shards/part{shard_index}.h5"
        shards.write_shard(root / path, records, {})
        entries.append({"path": path, "num_pairs": len(records)})
    manifest_io.write_manifest(
        root, {"format": shards.FORMAT, "version": shards.VERSION, "shards": entries, "config": {}}
    )
    return root, expected


def authors_pair_folder(root, train=True):
    """SC-SfMLearner-Release datasets/pair_folders.py, PairFolder.crawl_folders (pathlib for path.py)."""
    root = Path(root)
    scene_list_path = root / "train.txt" if train else root / "val.txt"
    with open(scene_list_path) as lines:
        scenes = [root / folder[:-1] for folder in lines]
    pair_set = []
    for scene in scenes:
        imgs = sorted(p for p in scene.glob("*.jpg") if p.is_file())
        intrinsics = sorted(p for p in scene.glob("*.txt") if p.is_file())
        for i in range(0, len(imgs) - 1, 2):
            intrinsic = np.genfromtxt(intrinsics[int(i / 2)]).astype(np.float32).reshape((3, 3))
            pair_set.append({"intrinsics": intrinsic, "tgt": imgs[i], "ref_imgs": [imgs[i + 1]], "scene": scene.name})
    return pair_set


def _read(path):
    import cv2

    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def test_val_txt_is_empty_by_default(dataset, tmp_path):
    """The authors' train.py reads val.txt with loaders that need depth ground truth or sequence
    folders, not pair folders: by default every pair folder is in train.txt and val.txt is empty."""
    src, expected = dataset
    summary = export(src, tmp_path / "sc", "sc-depth")
    assert (tmp_path / "sc" / "val.txt").read_text() == ""
    assert len((tmp_path / "sc" / "train.txt").read_text().split()) == len(summary["sequences"]) == 3
    assert {s["split"] for s in summary["sequences"]} == {"train"}


def test_export_reads_back_with_the_authors_loader(dataset, tmp_path):
    src, expected = dataset
    out = tmp_path / "sc"
    summary = export(src, out, "sc-depth", val_fraction=0.3)
    assert summary["num_pairs"] == sum(SEQUENCES.values())

    for name in ("train.txt", "val.txt"):
        text = (out / name).read_text()
        assert text == "" or text.endswith("\n")
        assert all(line and line == line.strip() for line in text.split("\n")[:-1])
    folders = {s["folder"]: s for s in summary["sequences"]}
    assert set(folders) == {"kitchen-seq-01", "kitchen-seq-02", "office_seq"}
    for folder in folders:
        files = sorted(p.name for p in (out / folder).iterdir())
        assert all(f.endswith(("_0.jpg", "_1.jpg", "_cam.txt")) for f in files)
        assert 2 * len([f for f in files if f.endswith(".txt")]) == len([f for f in files if f.endswith(".jpg")])

    samples = authors_pair_folder(out, train=True) + authors_pair_folder(out, train=False)
    val_lines = (out / "val.txt").read_text().split()
    assert len(val_lines) == 1 and {s["split"] for s in summary["sequences"]} == {"train", "val"}
    assert len(samples) == sum(SEQUENCES.values())
    by_scene = {}
    for s in samples:
        by_scene.setdefault(s["scene"], []).append(s)
    for folder, info in folders.items():
        records = expected[info["sequence"]]
        got = by_scene[folder]
        assert len(got) == len(records)
        for sample, rec in zip(got, records):
            assert np.allclose(sample["intrinsics"], rec.K, atol=1e-5)
            assert np.abs(_read(sample["tgt"]).astype(int) - rec.image0).mean() < 3
            assert np.abs(_read(sample["ref_imgs"][0]).astype(int) - rec.image1).mean() < 3
    assert json.loads((out / "export.json").read_text())["source_fingerprint"] == summary["source_fingerprint"]


def test_export_refuses_a_non_empty_folder_and_unknown_formats(dataset, tmp_path):
    src, _ = dataset
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("")
    with pytest.raises(InputError):
        export(src, tmp_path / "busy")
    with pytest.raises(ConfigError):
        export(src, tmp_path / "new", "monodepth2")
    assert not (tmp_path / "new").exists() and not (tmp_path / "new.partial").exists()


def test_overwrite_replaces_only_an_earlier_export_and_keeps_it_until_the_new_one_is_whole(
    dataset, tmp_path, monkeypatch
):
    """A rerun of export into its own earlier output was refused with no way to replace it."""
    src, _ = dataset
    out = tmp_path / "out"
    export(src, out)
    (out / "stale.txt").write_text("from before")
    with pytest.raises(InputError, match="exists and is not an empty folder"):
        export(src, out)  # without --overwrite: refused, as before
    result = CliRunner().invoke(export_command, [str(src), str(out), "--overwrite", "--val-fraction", "0.5"])
    assert result.exit_code == 0, result.output
    assert not (out / "stale.txt").exists() and (out / "val.txt").read_text().strip()  # the new export
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no old or partial folder left beside it
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    refused = CliRunner().invoke(main, ["export", str(src), str(mine), "--overwrite"])
    assert refused.exit_code == 2 and "replaces only an earlier export" in refused.output
    assert (mine / "notes.txt").read_text() == "mine"

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    monkeypatch.setattr("weakrect.dataset.export.np.savetxt", fail)
    with pytest.raises(WeakrectError, match="No space left on device"):
        export(src, out, overwrite=True)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # the earlier export is intact


def test_folder_names_are_safe_and_distinct():
    used = set()
    assert folder_name("a/b", used) == "a-b"
    assert folder_name("a-b", used) == "a-b_2"
    assert folder_name("../x y", used) == "-x_y"
    assert folder_name("", used) == "sequence"


def test_export_command(dataset, tmp_path):
    src, _ = dataset
    result = CliRunner().invoke(export_command, [str(src), str(tmp_path / "out"), "--format", "sc-depth"])
    assert result.exit_code == 0, result.output
    assert "exported 12 pairs of 3 sequences" in result.output
    assert (tmp_path / "out" / "train.txt").is_file()
    assert "[default: sc-depth]" in CliRunner().invoke(export_command, ["--help"]).output


def test_export_reports_progress_and_warns_when_one_sequence_leaves_val_empty(dataset, tmp_path):
    src, expected = dataset
    seen = []
    export(src, tmp_path / "all", "sc-depth", progress=lambda done, total: seen.append((done, total)))
    total = sum(len(v) for v in expected.values())
    assert seen == [(n, total) for n in range(1, total + 1)]
    # a dataset of one sequence: --val-fraction cannot hold a sequence out, and says so
    one = tmp_path / "one"
    records = expected["office seq"]
    shards.write_shard(one / "shards" / "s.h5", records, {})
    manifest_io.write_manifest(
        one,
        {
            "format": shards.FORMAT,
            "version": shards.VERSION,
            "shards": [{"path": "shards/s.h5", "num_pairs": len(records)}],
            "config": {},
        },
    )
    result = CliRunner().invoke(export_command, [str(one), str(tmp_path / "out1"), "--val-fraction", "0.3"])
    assert result.exit_code == 0, result.output
    assert "(1 train, 0 val)" in result.output and "val.txt is empty" in result.output
    assert (tmp_path / "out1" / "val.txt").read_text() == ""
    result = CliRunner().invoke(export_command, [str(src), str(tmp_path / "out3"), "--val-fraction", "0.3"])
    assert result.exit_code == 0 and "(2 train, 1 val)" in result.output and "val.txt is empty" not in result.output


def test_export_never_touches_a_folder_of_the_users_beside_directory(dataset, tmp_path, monkeypatch):
    """The layout is built under a fresh hidden name: a user's ``DIRECTORY.partial`` (or another
    export's) is left alone, and a failed export leaves no temporary folder behind."""
    src, _ = dataset
    mine = tmp_path / "out.partial"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    export(src, tmp_path / "out")
    assert (mine / "notes.txt").read_text() == "mine"
    assert (tmp_path / "out" / "train.txt").is_file()
    assert oct((tmp_path / "out").stat().st_mode & 0o777) != oct(0o700)

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("weakrect.dataset.export.np.savetxt", fail)
    with pytest.raises(WeakrectError, match=r"cannot write .*No space left on device; \d+ MiB free") as failed:
        export(src, tmp_path / "out2")
    assert failed.value.exit_code == 1  # a failure during work, not bad input (it was exit 2, with no reason)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "out.partial"]
