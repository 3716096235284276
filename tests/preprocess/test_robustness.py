"""Resume, atomic shards, configuration clashes, bad input, and inspect on damaged data."""

import shutil
import signal
import subprocess
import sys
import time

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FAST, FAST_ARGS, pairs_of

import weakrect
from weakrect.cli import main
from weakrect.dataset import manifest as manifest_io
from weakrect.dataset import reader, shards
from weakrect.errors import ConfigError, DatasetError, InputError
from weakrect.preprocess import PreprocessConfig, preprocess


@pytest.fixture(scope="module")
def reference(small_synthetic, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ds"
    preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST))
    return out, pairs_of(out)


def test_interrupt_then_resume_equals_uninterrupted(small_synthetic, reference, tmp_path):
    out = tmp_path / "ds"
    seen = []

    def stop_after_two(event, **info):
        if event == "unit":
            seen.append(info["shard"])
            if len(seen) == 2:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST), progress=stop_after_two)
    assert not (out / "manifest.json").exists()
    cached = list((out / ".work" / "features").rglob("*.npz"))
    assert len(cached) == 6  # SIFT of every key frame ran ahead of the units and is kept for the resume
    # power loss in the middle of the next shard: a partial file, and a damaged file under a final name
    (out / "shards" / "leftover.h5.partial").write_bytes(b"\x89HDF\r\n")
    # the workers may finish (and write) a unit or two more before the interrupt reaches them
    finished = sorted((out / "shards").glob("*.h5"))
    assert len(finished) >= 2
    finished[0].write_bytes(finished[0].read_bytes()[:200])
    events = []
    preprocess(
        small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST), progress=lambda e, **i: events.append((e, i))
    )
    plan = next(i for e, i in events if e == "plan")
    assert plan["reused_units"] == len(finished) - 1  # every intact shard is reused, the damaged one redone
    assert plan["feature_frames"] == 0  # and no key frame's SIFT is computed again
    assert pairs_of(out) == reference[1]
    assert not list(out.rglob("*.partial"))
    assert not (out / ".work").exists()


@pytest.mark.parametrize("name", ["bf16", "int8"])
def test_accelerated_matchers_write_the_same_dataset(name, small_synthetic, reference, tmp_path):
    from weakrect.preprocess import matching

    if matching.engine(name) is None:
        pytest.skip(f"the {name} engine is not available or failed its self-test here: {matching._ENGINES[name][1]}")
    manifest = preprocess(small_synthetic["dir"], tmp_path / "ds", PreprocessConfig.from_dict(FAST), matcher=name)
    assert manifest["options"]["matcher"] == name
    assert pairs_of(tmp_path / "ds") == reference[1]


def test_compression_choices_store_the_same_pixels(small_synthetic, reference, tmp_path):
    for choice in ("gzip", "none"):
        out = tmp_path / choice
        r = CliRunner().invoke(
            main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS, "--compression", choice]
        )
        assert r.exit_code == 0, r.output
        assert pairs_of(out) == reference[1]
        path, group = next(reader.iter_pair_refs(out))
        with h5py.File(path, "r") as f:
            assert f[group]["image0"].compression == (None if choice == "none" else choice)
    path, group = next(reader.iter_pair_refs(reference[0]))
    with h5py.File(path, "r") as f:
        assert f[group]["image0"].compression == "lzf"  # the default
    r = CliRunner().invoke(
        main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "x"), *FAST_ARGS, "--compression", "zip"]
    )
    assert r.exit_code == 2 and "--compression" in r.output


def test_kill_9_mid_run_then_resume(small_synthetic, reference, tmp_path):
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "weakrect.cli", "preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list(out.glob("shards/*.h5")):
        time.sleep(0.01)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert pairs_of(out) == reference[1]


def test_sigterm_stops_cleanly_then_resume(small_synthetic, reference, tmp_path):
    """SIGTERM (kill, timeout, a cluster's limit) stops as Ctrl-C does: exit 143 and one message, not
    the native stack dump of the failure handler pycolmap's import installs; no manifest; a rerun
    completes the same dataset."""
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "weakrect.cli", "preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list(out.glob("shards/*.h5")):
        time.sleep(0.01)  # until the first unit is written: at work, pycolmap imported, workers started
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert "terminated (SIGTERM)" in stderr and "*** Aborted" not in stderr and "stack trace" not in stderr
    assert not (out / "manifest.json").exists()
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert pairs_of(out) == reference[1]


def test_different_configuration_is_refused_unless_overwrite(small_synthetic, reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference[0], out)
    other = dict(FAST, pose={"seed": 7})
    with pytest.raises(ConfigError, match="--overwrite"):
        preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(other))
    r = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS, "--seed", "7"])
    assert r.exit_code == 2 and "--overwrite" in r.output
    r = CliRunner().invoke(
        main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS, "--seed", "7", "--overwrite"]
    )
    assert r.exit_code == 0, r.output
    # an unrelated non-empty folder is never cleared
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    with pytest.raises(InputError, match="not a weakrect dataset"):
        preprocess(small_synthetic["dir"], tmp_path / "mine", PreprocessConfig.from_dict(FAST), overwrite=True)
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_corrupt_frames_are_skipped_and_counted(small_synthetic, tmp_path, caplog):
    """Counted per pair, reported once a frame (however many units it is in)."""
    raw = tmp_path / "room"
    shutil.copytree(small_synthetic["dir"], raw)
    (raw / "frame-000020.color.png").write_bytes(b"")
    data = (raw / "frame-000040.color.png").read_bytes()
    (raw / "frame-000040.color.png").write_bytes(data[: len(data) // 3])
    r = CliRunner().invoke(main, ["preprocess", str(raw), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 0, r.output
    manifest = manifest_io.load_manifest(tmp_path / "ds")
    seq = manifest["sequences"][0]
    assert seq["corrupt_frames"] == ["frame-000020.color.png", "frame-000040.color.png"]
    assert seq["rejected"]["corrupt_frame"] == 9  # every pair touching either frame
    assert "frame-000020.color.png" in r.output
    warnings = [rec.getMessage() for rec in caplog.records if "corrupt or unreadable frame" in rec.getMessage()]
    assert sorted(warnings) == [f"corrupt or unreadable frame skipped: room/{f}" for f in seq["corrupt_frames"]]
    for path, group in reader.iter_pair_refs(tmp_path / "ds"):
        with h5py.File(path) as f:
            assert {f[group].attrs["frame0"], f[group].attrs["frame1"]}.isdisjoint(seq["corrupt_frames"])


def test_short_sequence_skipped_with_warning(small_synthetic, tmp_path):
    raw = tmp_path / "root"
    shutil.copytree(small_synthetic["dir"], raw / "long")
    (raw / "short").mkdir()
    shutil.copy(small_synthetic["dir"] / "frame-000000.color.png", raw / "short")
    shutil.copy(small_synthetic["dir"] / "camera-intrinsics.txt", raw / "short")
    r = CliRunner().invoke(main, ["preprocess", str(raw), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 0, r.output
    assert "short" in r.output and "too short" in r.output
    assert manifest_io.load_manifest(tmp_path / "ds")["totals"]["skipped_sequences"] == 1


def test_mixed_sizes_and_bad_intrinsics_name_the_file(small_synthetic, tmp_path):
    raw = tmp_path / "room"
    shutil.copytree(small_synthetic["dir"], raw)
    cv2.imwrite(str(raw / "frame-000030.color.png"), np.zeros((100, 100, 3), np.uint8))
    r = CliRunner().invoke(main, ["preprocess", str(raw), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 2 and "frame-000030.color.png" in r.output and "mixed" in r.output
    assert "Traceback" not in r.output
    bad = tmp_path / "K.txt"
    bad.write_text("1 2 3 4")
    r = CliRunner().invoke(
        main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds2"), "--intrinsics", str(bad)]
    )
    assert r.exit_code == 2 and "K.txt" in r.output


def test_video_input_and_unreadable_video(small_synthetic, tmp_path):
    video = tmp_path / "clip.mp4"
    frames = sorted(small_synthetic["dir"].glob("*.color.png"))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 30, (320, 240))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write mp4")
    for f in frames:
        writer.write(cv2.imread(str(f)))
    writer.release()
    shutil.copy(small_synthetic["dir"] / "camera-intrinsics.txt", tmp_path / "clip.cam.txt")
    manifest = preprocess(video, tmp_path / "ds", PreprocessConfig.from_dict(FAST))
    seq = manifest["sequences"][0]
    assert seq["name"] == "clip.mp4" and seq["kind"] == "video" and seq["frames"] == len(frames)
    assert manifest["num_pairs"] > 0
    path, group = next(reader.iter_pair_refs(tmp_path / "ds"))
    with h5py.File(path) as f:
        assert f[group].attrs["frame0"] == "000000"
    (tmp_path / "broken.mp4").write_bytes(b"not a video at all")
    shutil.copy(small_synthetic["dir"] / "camera-intrinsics.txt", tmp_path / "broken.cam.txt")
    with pytest.raises(InputError, match="broken.mp4"):
        preprocess(tmp_path / "broken.mp4", tmp_path / "ds3", PreprocessConfig.from_dict(FAST))


def test_inspect_verifies_and_flags_damage(reference, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(reference[0], out)
    r = CliRunner().invoke(main, ["inspect", str(out), "--sheet", str(tmp_path / "sheet.png")])
    assert r.exit_code == 0, r.output
    assert "verified" in r.output
    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet is not None and sheet.shape[1] == 2 * 160 + 4
    victim = next(p for p in sorted((out / "shards").glob("*.h5")) if shards.read_unit_attrs(p)["kept_pairs"] > 0)
    with h5py.File(victim, "r+") as f:
        del f[shards.pair_groups(f)[0] + "/image1"]
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert r.exit_code == 1 and victim.name in r.output
    victim.write_bytes(b"garbage")
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert r.exit_code == 1 and "unreadable" in r.output
    # not a dataset at all: bad input (exit 2), as for train, eval --pairs and export
    for command in (["inspect", str(tmp_path / "nothing")], ["export", str(tmp_path), str(tmp_path / "x")]):
        r = CliRunner().invoke(main, command)
        assert r.exit_code == 2 and "is not a weakrect dataset (no manifest.json)" in r.output, command
    for bad in (["--pairs", "0"], ["--pairs", "-1"], ["--sheet", str(tmp_path)]):  # refused before any work
        r = CliRunner().invoke(main, ["inspect", str(reference[0]), "--sheet", str(tmp_path / "s.png"), *bad])
        assert r.exit_code == 2 and "Invalid value" in r.output, bad


def _flip_byte(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x04
    path.write_bytes(bytes(data))


def test_checksums_catch_a_flipped_byte_that_would_read_as_data(reference, tmp_path):
    """One flipped bit in an lzf-compressed image, or in a stored rotation, is found by inspect (exit 1);
    written without checksums (as shards were before), the same damage reads back as other data."""
    out = tmp_path / "ds"
    shutil.copytree(reference[0], out)
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert r.exit_code == 0 and "every byte matching its checksum" in r.output, r.output
    victim = next(p for p in sorted((out / "shards").glob("*.h5")) if shards.read_unit_attrs(p)["kept_pairs"] > 0)
    with h5py.File(victim, "r") as f:
        group = shards.pair_groups(f)[0]
        pair = shards.read_pair(f, group)
        assert f[group]["image0"].fletcher32 and shards.has_checksums(f, group)
        chunk = f[group]["image1"].id.get_chunk_info(0)
    original = victim.read_bytes()
    rotation = original.find(pair["R"].tobytes())
    assert rotation > 0  # stored compact, in its (checksummed) object header
    for offset in (chunk.byte_offset + chunk.size // 2, rotation + 3):
        victim.write_bytes(original)
        _flip_byte(victim, offset)
        r = CliRunner().invoke(main, ["inspect", str(out)])
        assert r.exit_code == 1 and victim.name in r.output, (offset, r.output)
        # and a reader refuses it, typed, naming the shard (the dataset closed on the way out: HDF5 would
        # serve the next open of the same file from this one's cache)
        with pytest.raises(DatasetError, match=victim.name), weakrect.open_dataset(out) as ds:
            for i in range(len(ds)):
                ds[i]
    # a shard written before checksums were stored still reads; inspect says how many pairs it could not check
    victim.write_bytes(original)
    with h5py.File(victim, "r") as f:
        pairs = [shards.read_pair(f, g) for g in shards.pair_groups(f)]
        root_attrs = dict(f.attrs)
    with h5py.File(victim, "w") as f:
        f.attrs.update(root_attrs)
        for i, p in enumerate(pairs):
            g = f.create_group(f"pairs/{i:06d}")
            for name, value in p.items():
                if isinstance(value, np.ndarray):
                    g.create_dataset(name, data=value, **({"chunks": value.shape} if value.ndim == 3 else {}))
                else:
                    g.attrs[name] = value
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert r.exit_code == 0 and f"{len(pairs)} pair(s) were written without checksums" in r.output, r.output
    # the control: the same arrays written the old way, without checksums, and the same flips
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        g = f.create_group("pairs/000000")
        g.create_dataset("image1", data=pair["image1"], chunks=pair["image1"].shape, compression="lzf")
        g.create_dataset("R", data=pair["R"])
        chunk = g["image1"].id.get_chunk_info(0)
    good = plain.read_bytes()
    _flip_byte(plain, good.find(pair["R"].tobytes()) + 3)
    with h5py.File(plain, "r") as f:
        damaged = f["pairs/000000/R"][()]  # reads without complaint
    assert not np.array_equal(damaged, pair["R"]) and np.abs(damaged - pair["R"]).max() > 0
    plain.write_bytes(good)
    _flip_byte(plain, chunk.byte_offset + chunk.size // 2)
    try:
        with h5py.File(plain, "r") as f:
            assert not np.array_equal(f["pairs/000000/image1"][()], pair["image1"])  # silently other pixels
    except OSError:
        pass  # or lzf itself notices, depending on where the bit falls


def test_a_manifests_config_fed_back_reuses_every_shard(small_synthetic, tmp_path):
    """`weakrect config DATASET` writes the settings as TOML; --config with it reproduces the run: the same
    fingerprint, every shard reused (not rewritten), while the defaults would be refused."""
    out, runner = tmp_path / "ds", CliRunner()
    made = runner.invoke(
        main,
        [
            "preprocess",
            str(small_synthetic["dir"]),
            str(out),
            *FAST_ARGS,
            "--k",
            "3",
            "--set",
            "filter.min_inlier_ratio=0.55",
            "--no-antialias",
            "-q",
        ],
    )
    assert made.exit_code == 0, made.output
    first = manifest_io.load_manifest(out)
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.h5")}
    assert stamps and first["num_pairs"] > 0
    toml = tmp_path / "settings.toml"
    r = runner.invoke(main, ["config", str(out), "--out", str(toml)])
    assert r.exit_code == 0, r.output
    assert "min_inlier_ratio = 0.55" in toml.read_text() and "antialias = false" in toml.read_text()
    refused = runner.invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), "-q"])
    assert refused.exit_code == 2 and "--overwrite" in refused.output
    again = runner.invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), "--config", str(toml), "-q"])
    assert again.exit_code == 0, again.output
    second = manifest_io.load_manifest(out)
    assert second["fingerprint"] == first["fingerprint"] and second["config"] == first["config"]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("*.h5")} == stamps
    assert second["totals"] == first["totals"]
    # the averaging's summary of a sequence whose shards are all reused is the first run's, not lost
    graphs = [s["graph"] for s in first["sequences"]]
    assert all(g and g["edges"] > 0 for g in graphs)
    assert [s["graph"] for s in second["sequences"]] == graphs


@pytest.mark.parametrize(
    "text, message",
    [
        ("[1, 2, 3]", "not a weakrect-pairs manifest"),
        ('{"format": "weakrect-pairs", "version": "one", "shards": []}', "'version' must be"),
        ('{"format": "weakrect-pairs", "version": 0, "shards": []}', "'version' must be"),
        ('{"format": "weakrect-pairs", "version": 1}', "'shards' must be a list"),
        ('{"format": "weakrect-pairs", "version": 1, "shards": [{"num_pairs": 3}]}', "shard entry 0"),
        ('{"format": "weakrect-pairs", "version": 1, "shards": [], "num_pairs": "x"}', "'num_pairs' must"),
    ],
)
def test_a_manifest_that_is_json_but_not_a_manifest_is_one_clear_error(tmp_path, text, message):
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DatasetError, match=message):
        manifest_io.load_manifest(tmp_path)
    for command in (["inspect", str(tmp_path)], ["export", str(tmp_path), str(tmp_path / "x")]):
        r = CliRunner().invoke(main, command)
        assert r.exit_code == 1 and message.split("'")[0] in r.output and "Traceback" not in r.output, r.output


def test_a_manifest_with_only_what_the_conventions_require_is_summarised(reference, tmp_path):
    """CONVENTIONS.md asks for format, version, shards and config: another tool's manifest has no totals."""
    out = tmp_path / "ds"
    shutil.copytree(reference[0], out)
    m = manifest_io.load_manifest(out)
    manifest_io.write_manifest(out, {k: m[k] for k in ("format", "version", "shards", "config")})
    r = CliRunner().invoke(main, ["inspect", str(out)])
    assert r.exit_code == 0 and "no per-sequence summary" in r.output and "verified" in r.output, r.output


def test_an_output_path_that_cannot_be_a_folder_is_one_line_and_exit_2(small_synthetic, tmp_path):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for args in (
        ["preprocess", str(small_synthetic["dir"]), str(blocker / "sub"), *FAST_ARGS],
        ["synth", str(blocker / "sub"), "--frames", "2"],
    ):
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2 and "Not a directory" in r.output and "Traceback" not in r.output, (args, r.output)


def test_a_rerun_redoes_a_shard_whose_bytes_are_damaged(small_synthetic, reference, tmp_path, caplog):
    """A rerun reuses a finished shard only when every pair of it reads back, checksums included: a
    flipped byte in an image used to pass (only the shard's root attribute was read), and the rerun
    reported a dataset that inspect then rejected."""
    out = tmp_path / "ds"
    shutil.copytree(reference[0], out)
    victim = next(p for p in sorted((out / "shards").glob("*.h5")) if shards.read_unit_attrs(p)["kept_pairs"] > 0)
    with h5py.File(victim, "r") as f:
        chunk = f[shards.pair_groups(f)[0]]["image1"].id.get_chunk_info(0)
    _flip_byte(victim, chunk.byte_offset + chunk.size // 2)
    with caplog.at_level("WARNING", logger="weakrect"):
        preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST))
    assert f"redoing {victim.name}" in caplog.text
    assert pairs_of(out) == reference[1]
    assert CliRunner().invoke(main, ["inspect", str(out)]).exit_code == 0


def test_synth_writes_a_whole_sequence_into_a_new_folder_only(tmp_path, monkeypatch):
    """synth used to write into any folder, replacing some frames and the camera of a sequence there,
    and an interrupted one left what read as a complete, shorter sequence."""
    out = tmp_path / "seq"
    r = CliRunner().invoke(main, ["synth", str(out), "--frames", "2", "--width", "32", "--height", "24"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.glob("*.color.png")) == ["frame-000000.color.png", "frame-000001.color.png"]
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = CliRunner().invoke(main, ["synth", str(out), "--frames", "1", "--width", "16", "--height", "16"])
    assert r.exit_code == 2 and "not an empty folder" in r.output
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before

    from weakrect import synthetic

    real = synthetic.render_frame

    def interrupted(*args, **kwargs):
        if interrupted.calls == 1:
            raise KeyboardInterrupt
        interrupted.calls += 1
        return real(*args, **kwargs)

    interrupted.calls = 0
    monkeypatch.setattr("weakrect.synthetic.renderer.render_frame", interrupted)
    r = CliRunner().invoke(main, ["synth", str(tmp_path / "cut"), "--frames", "3", "--width", "32", "--height", "24"])
    assert r.exit_code == 130
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # nothing of the interrupted one


def _records(n=2, h=64, w=80):
    rng = np.random.default_rng(0)
    K = np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]])
    return [
        shards.PairRecord(
            image0=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            image1=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            K=K,
            R=np.eye(3),
            t=np.array([1.0, 0, 0]),
            R0=np.eye(3),
            R1=np.eye(3),
            sequence="seq",
            frame0=f"{i}.png",
            frame1=f"{i + 1}.png",
            num_inliers=50,
        )
        for i in range(n)
    ]


def test_a_full_disk_is_one_error_naming_the_shard_and_leaves_no_shard(tmp_path):
    """The kernel's own ENOSPC (the shard's temporary name linked to /dev/full): HDF5 writing to a
    full disk crashed the process in its flush (SIGSEGV); the shard is now built in memory and its
    write fails as an error naming the file and the space left."""
    from weakrect.errors import WeakrectError

    if not __import__("os").path.exists("/dev/full"):
        pytest.skip("no /dev/full on this system")
    path = tmp_path / "shards" / "unit.h5"
    path.parent.mkdir()
    (path.parent / (path.name + ".partial")).symlink_to("/dev/full")
    records = _records()
    with pytest.raises(WeakrectError, match=r"cannot write .*unit\.h5 .*No space left on device; \d+ MiB free"):
        shards.write_shard(path, records, {"unit": 0})
    assert list(path.parent.iterdir()) == []  # neither the shard nor its temporary name
    shards.write_shard(path, records, {"unit": 0})  # the disk has room again: the same call writes it
    with h5py.File(path, "r") as f:
        assert shards.has_checksums(f, "pairs/000001")
        back = shards.read_pair(f, "pairs/000001")
    assert np.array_equal(back["image1"], records[1].image1) and back["frame0"] == "1.png"


def test_preprocess_on_a_full_disk_exits_1_with_one_line_and_resumes(small_synthetic, reference, tmp_path, monkeypatch):
    import errno
    import pathlib

    real = pathlib.Path.write_bytes

    def full(self, data):
        if self.name.endswith(".h5.partial"):
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        return real(self, data)

    out = tmp_path / "ds"
    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    result = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS, "--jobs", "1"])
    assert result.exit_code == 1, result.output
    assert "error: cannot write" in result.output and "No space left on device" in result.output
    assert "Traceback" not in result.output
    assert not list(out.rglob("*.h5")) and not (out / "manifest.json").exists()
    monkeypatch.setattr(pathlib.Path, "write_bytes", real)
    again = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS, "--jobs", "1"])
    assert again.exit_code == 0, again.output
    assert pairs_of(out) == reference[1]


def _end_with(sig):
    """A task that ends its own (worker) process with ``sig``."""
    import os

    os.kill(os.getpid(), sig)


def test_a_crashed_worker_is_told_apart_from_one_killed_for_memory():
    """loky names the signal that ended a worker; the message used to blame memory for any death
    (a worker's segmentation fault on a full disk too)."""
    import joblib

    from weakrect.preprocess.backends import worker_death

    def ended(sig):
        try:
            joblib.Parallel(n_jobs=2)(joblib.delayed(_end_with)(sig) for _ in range(2))
        except Exception as exc:  # noqa: BLE001 (loky's TerminatedWorkerError)
            return worker_death(exc)
        raise AssertionError("the workers survived their signal")

    assert "want of memory" in ended(signal.SIGKILL) and "SIGKILL" in ended(signal.SIGKILL)
    crashed = ended(signal.SIGSEGV)
    assert "crashed" in crashed and "SIGSEGV" in crashed and "memory" not in crashed


def test_the_contact_sheets_format_follows_its_name(reference, tmp_path):
    """``--sheet s.jpg`` wrote PNG bytes under a .jpg name; an unknown suffix is now refused."""
    out, _ = reference
    runner = CliRunner()
    for name, magic in (("s.jpg", b"\xff\xd8\xff"), ("s.png", b"\x89PNG"), ("s.JPEG", b"\xff\xd8\xff")):
        result = runner.invoke(main, ["inspect", str(out), "--sheet", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        assert (tmp_path / name).read_bytes()[: len(magic)] == magic
        assert cv2.imread(str(tmp_path / name)) is not None
    refused = runner.invoke(main, ["inspect", str(out), "--sheet", str(tmp_path / "s.gif")])
    assert refused.exit_code == 2 and "written as .png or .jpg, not .gif" in refused.output
    assert not (tmp_path / "s.gif").exists()


def test_no_more_workers_start_than_the_run_has_tasks(small_synthetic, reference, tmp_path):
    """``--jobs 64`` on a run of a few tasks started 64 loky workers (9.5 s of start-up for 2 units);
    the plan now caps the workers at the tasks, says so in its event, and the output is the same."""
    events = {}
    one_unit = {**FAST, "sampling": {**FAST["sampling"], "unit_size": 10}, "execution": {"jobs": 64}}
    config = PreprocessConfig.from_dict(one_unit)
    preprocess(small_synthetic["dir"], tmp_path / "ds", config, progress=lambda e, **i: events.setdefault(e, i))
    assert events["plan"]["units"] == 1
    # the tasks: the unit's two-view task (graph mode) and its warp task, and the feature tasks
    assert 2 <= events["plan"]["workers"] <= 2 + events["plan"]["feature_frames"]
    assert sorted(pairs_of(tmp_path / "ds")) == sorted(reference[1])  # the same pairs, in one shard


def test_two_threads_build_shards_of_one_name_at_once(tmp_path):
    """Shards are built in memory by HDF5, which took two in-memory files of one name (the same unit
    of one sequence, two OUTPUTs, built by two threads: Dask's threaded workers) for one file."""
    import threading

    records, errors = _records(n=6), []

    def build(folder):
        try:
            for _ in range(5):
                shards.write_shard(tmp_path / folder / "seq.u00000.h5", records, {"unit": 0})
        except Exception as exc:  # noqa: BLE001 (collected for the assertion)
            errors.append(exc)

    threads = [threading.Thread(target=build, args=(name,)) for name in ("A", "B")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    for name in ("A", "B"):
        with h5py.File(tmp_path / name / "seq.u00000.h5", "r") as f:
            assert np.array_equal(shards.read_pair(f, "pairs/000005")["image0"], records[5].image0)


def test_the_worker_cap_counts_the_cores_joblib_counts_and_keeps_two(monkeypatch):
    """-1 is one worker per core this process may use (joblib's count: affinity and cgroup quotas, not
    os.cpu_count's every core of the host); a run with fewer tasks than that gets as many workers as
    tasks, never fewer than two when more than one was asked for."""
    import joblib

    from weakrect import hardware
    from weakrect.preprocess import driver

    monkeypatch.setattr(joblib, "cpu_count", lambda *a, **k: 4)
    assert hardware.usable_cores() == 4
    assert [driver.capped_jobs(-1, n) for n in (0, 1, 3, 4, 100)] == [2, 2, 3, 4, 4]
    assert [driver.capped_jobs(64, n) for n in (1, 10, 100)] == [2, 10, 64]
    assert driver.capped_jobs(1, 100) == 1 and driver.capped_jobs(2, 1) == 2
