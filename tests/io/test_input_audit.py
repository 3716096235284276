"""Inputs a user's folders hold that the first rounds got wrong: a static camera's identical frames,
hidden and file-server files, ffmpeg's dotted frame indices, ``.`` as input, clashing sequence names,
links back up the tree, colour frames in a folder named like masks, two calibrations in one folder,
mixed frame sizes, and stats measuring a pair by what else is in the input."""

from __future__ import annotations

import logging
import os
import re
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FAST, FAST_ARGS, pairs_of

from weakrect.cli import main
from weakrect.errors import InputError
from weakrect.io import frames, sequences
from weakrect.preprocess import PreprocessConfig, preprocess
from weakrect.stats import measure


def _frames_only(src, dst, names=None):
    """The colour frames of a rendered sequence (optionally only ``names``) and its intrinsics."""
    dst.mkdir(parents=True)
    shutil.copy(src / "camera-intrinsics.txt", dst)
    for f in sorted(src.glob("frame-*.color.png")):
        if names is None or f.name in names:
            shutil.copy(f, dst)
    return dst


def test_a_static_camera_keeps_no_pair_and_says_low_parallax(seven_scenes, tmp_path):
    """Identical frames (a tripod, a clip extracted at twice its frame rate): the pose was 180 deg
    about the optical axis on about half of the pairs, its "parallax" passed the filter, and on square
    frames nothing else caught it: both stored frames turned by 90 deg."""
    seq = tmp_path / "tripod"
    seq.mkdir()
    image = cv2.imread(str(seven_scenes / "frame-000000.color.jpg"))[:, 80:560]  # square: 480x480
    for i in range(6):
        cv2.imwrite(str(seq / f"frame-{i:06d}.color.png"), image)
    K = np.loadtxt(seven_scenes / "camera-intrinsics.txt")
    K[0, 2] -= 80
    np.savetxt(seq / "cam.txt", K)
    cfg = PreprocessConfig.from_dict({**FAST, "rectify": {"width": 128, "height": 128}})
    totals = preprocess(seq, tmp_path / "ds", cfg)["totals"]
    assert totals["kept_pairs"] == 0 and totals["candidate_pairs"] == 15
    assert {reason for reason, n in totals["rejected"].items() if n} == {"low_parallax"}
    r = CliRunner().invoke(main, ["preprocess", str(seq), str(tmp_path / "ds2"), *FAST_ARGS, "--size", "128x128"])
    assert r.exit_code == 1 and "too little translation" in r.output and "stood still" in r.output


def test_hidden_and_file_server_files_are_never_frames(small_synthetic, tmp_path):
    """macOS writes ``._name`` beside every file on exFAT and network shares, Synology keeps JPEG
    thumbnails in ``@eaDir/``: neither may become a frame or a sequence."""
    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    names = frames.frame_names(seq)
    for name in names:
        (seq / f"._{name}").write_bytes(b"\x00\x05\x16\x07" + bytes(60))  # an AppleDouble header
    shutil.copy(seq / names[0], seq / ".hidden.png")
    thumbs = seq / "@eaDir" / names[0]
    thumbs.mkdir(parents=True)
    cv2.imwrite(str(thumbs / "SYNOPHOTO_THUMB_S.jpg"), np.full((60, 80, 3), 128, np.uint8))
    assert frames.frame_names(seq) == names
    found = sequences.discover_sequences(tmp_path)
    assert [(s.name, s.frames) for s in found] == [("room", names)]


def test_ffmpeg_dotted_indices_sort_by_index_and_time_stamps_by_value():
    clip = [f"GX010023.{i}.jpg" for i in (10, 1, 2, 11, 20, 3)]
    assert frames.natural_order(clip) == [f"GX010023.{i}.jpg" for i in (1, 2, 3, 10, 11, 20)]
    stamps = ["1305031102.1.png", "1305031102.0333333.png", "1305031101.9.png"]
    assert frames.natural_order(stamps) == [stamps[2], stamps[1], stamps[0]]
    # an order that never depends on how the file system lists the folder
    assert frames.natural_order(["a.01.png", "a.1.png"]) == frames.natural_order(["a.1.png", "a.01.png"])


def test_dot_as_input_names_the_folder(small_synthetic, tmp_path, monkeypatch):
    seq = _frames_only(small_synthetic["dir"], tmp_path / "kitchen")
    monkeypatch.chdir(seq)
    assert [s.name for s in sequences.discover_sequences(".")] == ["kitchen"]
    monkeypatch.chdir(seq.parent)
    assert [s.name for s in sequences.discover_sequences("kitchen/")] == ["kitchen"]


def test_a_root_whose_own_frames_clash_with_a_sub_folder_is_refused(small_synthetic, tmp_path):
    root = _frames_only(small_synthetic["dir"], tmp_path / "take")
    _frames_only(small_synthetic["dir"], root / "take")
    with pytest.raises(InputError, match="share a name"):
        sequences.discover_sequences(root)
    r = CliRunner().invoke(main, ["preprocess", str(root), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 2 and "share a name" in r.output and "Traceback" not in r.output


def test_a_link_back_up_the_tree_is_walked_once(small_synthetic, tmp_path, caplog):
    root = tmp_path / "root"
    _frames_only(small_synthetic["dir"], root / "seq")
    os.symlink("..", root / "seq" / "up")
    elsewhere = _frames_only(small_synthetic["dir"], tmp_path / "elsewhere")
    os.symlink(elsewhere, root / "linked")  # a link to a folder outside the root is followed
    with caplog.at_level(logging.WARNING, logger="weakrect"):
        found = sequences.discover_sequences(root)
    assert [s.name for s in found] == ["linked", "seq"]
    assert "already walked" in caplog.text


def test_colour_frames_in_a_folder_named_like_masks_are_named_in_a_warning(small_synthetic, tmp_path, caplog):
    root = tmp_path / "takes"
    _frames_only(small_synthetic["dir"], root / "normal")  # a take at normal speed
    _frames_only(small_synthetic["dir"], root / "fast")
    depth = root / "fast" / "depth"
    depth.mkdir()
    for f in sorted(small_synthetic["dir"].glob("*.depth.png")):
        shutil.copy(f, depth / f.name.replace(".depth", ""))  # 16-bit single-channel: no warning
    with caplog.at_level(logging.WARNING, logger="weakrect"):
        found = sequences.discover_sequences(root)
    assert [s.name for s in found] == ["fast"]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "normal" in warned[0] and "rename" in warned[0]


def test_two_calibrations_that_disagree_are_refused(small_synthetic, tmp_path):
    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    K = np.loadtxt(seq / "camera-intrinsics.txt")
    np.savetxt(seq / "cam.txt", K)
    assert [s.name for s in sequences.discover_sequences(seq)] == ["room"]  # the same K twice is fine
    K[0, 0] *= 1.1
    np.savetxt(seq / "cam.txt", K)
    with pytest.raises(InputError, match="cam.txt and camera-intrinsics.txt give different intrinsics"):
        sequences.discover_sequences(seq)
    r = CliRunner().invoke(main, ["preprocess", str(seq), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 2 and "different intrinsics" in r.output
    r = CliRunner().invoke(
        main, ["preprocess", str(seq), str(tmp_path / "ds"), *FAST_ARGS, "--intrinsics", "300,300,160,120"]
    )
    assert r.exit_code == 0, r.output  # the command line's K settles it


def test_mixed_sizes_name_the_odd_frame_even_when_it_comes_first(small_synthetic, tmp_path):
    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    first = frames.frame_names(seq)[0]
    cv2.imwrite(str(seq / first), np.zeros((120, 160, 3), np.uint8))
    r = CliRunner().invoke(main, ["preprocess", str(seq), str(tmp_path / "ds"), *FAST_ARGS])
    assert r.exit_code == 2 and "mixed frame sizes" in r.output
    # the majority's size first, then the odd frame by name
    assert r.output.index("5 320x240") < r.output.index(f"1 160x120 ({first})")


def test_stats_measures_a_pair_the_same_whatever_else_the_input_holds(small_synthetic, tmp_path):
    alone = _frames_only(small_synthetic["dir"], tmp_path / "alone" / "room")
    _frames_only(small_synthetic["dir"], tmp_path / "beside" / "another")
    shutil.copytree(alone, tmp_path / "beside" / "room")

    def measured(root):
        pairs = measure.raw_match_pairs(root, every=1, seed=0)
        return {(p.sequence, p.frame0, p.frame1): p.rotation_deg for p in pairs if hasattr(p, "rotation_deg")}

    a, b = measured(tmp_path / "alone"), measured(tmp_path / "beside")
    assert a and all(b[("room", *key[1:])] == value for key, value in a.items())


def test_the_same_frames_give_the_same_pairs_after_the_fixes(small_synthetic, tmp_path):
    """The walk's new rules leave an ordinary sequence's dataset as it was."""
    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    a = preprocess(seq, tmp_path / "a", PreprocessConfig.from_dict(FAST))
    b = preprocess(small_synthetic["dir"], tmp_path / "b", PreprocessConfig.from_dict(FAST))
    assert a["num_pairs"] == b["num_pairs"] > 0
    assert [p[:2] for p in pairs_of(tmp_path / "a")] == [p[:2] for p in pairs_of(tmp_path / "b")]


def test_a_folder_that_cannot_be_listed_stops_the_run_naming_it(small_synthetic, tmp_path, monkeypatch):
    """(Root reads any folder, so the refusal is simulated where os.walk lists folders.)"""
    root = tmp_path / "root"
    _frames_only(small_synthetic["dir"], root / "s1")
    _frames_only(small_synthetic["dir"], root / "s2")
    real = os.scandir

    def scandir(path="."):
        if str(path).endswith("s2"):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)

    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.raises(InputError, match=r"cannot list .*s2: Permission denied"):
        sequences.discover_sequences(root)


def test_an_overwrite_stopped_half_way_is_cleared_by_the_next_run(small_synthetic, tmp_path):
    """The run file goes last; a folder of weakrect's own leftovers (shards, no run file, no manifest)
    is taken again, not refused as a foreign folder."""
    out = tmp_path / "ds"
    preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST))
    expected = pairs_of(out)
    (out / "manifest.json").unlink()
    (out / ".weakrect-run.json").unlink()
    for shard in sorted((out / "shards").glob("*.h5"))[:2]:
        shard.unlink()
    preprocess(small_synthetic["dir"], out, PreprocessConfig.from_dict(FAST))
    assert pairs_of(out) == expected


def test_an_intrinsics_file_with_a_byte_order_mark_reads(small_synthetic, tmp_path):
    """Windows' Notepad starts a UTF-8 text file with a byte-order mark: the intrinsics file was
    refused ("could not convert string to float: '\\ufeff290'")."""
    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    text = (seq / "camera-intrinsics.txt").read_text()
    (seq / "camera-intrinsics.txt").write_text(text.replace("\n", "\r\n"), encoding="utf-8-sig")
    (found,) = sequences.discover_sequences(seq)
    np.testing.assert_allclose(found.K, small_synthetic["K"], rtol=1e-6)
    (seq / "camera-intrinsics.txt").write_bytes(b"\xff\xfe\x00garbage")  # not text at all: a typed error
    with pytest.raises(InputError, match="camera-intrinsics.txt"):
        sequences.discover_sequences(seq)


def test_weakrects_own_output_inside_the_input_is_never_a_sequence(small_synthetic, tmp_path, caplog):
    """An OUTPUT written inside its INPUT, with a contact sheet in it, and an export beside it: the
    rerun took the sheet (and the export's JPEGs) for sequences and stopped for want of their
    intrinsics. Now they are skipped and named in the log, and the rerun finds the same one sequence."""
    root = tmp_path / "nest"
    _frames_only(small_synthetic["dir"], root / "seqA")
    runner = CliRunner()
    out = root / "ds"
    first = runner.invoke(main, ["preprocess", str(root), str(out), *FAST_ARGS])
    assert first.exit_code == 0, first.output
    assert runner.invoke(main, ["inspect", str(out), "--sheet", str(out / "sheet.png")]).exit_code == 0
    exported = runner.invoke(main, ["export", str(out), str(root / "exported")])
    assert exported.exit_code == 0, exported.output
    assert sorted(p.name for p in (root / "exported").rglob("*.jpg"))  # the export holds frame-like JPEGs
    with caplog.at_level(logging.INFO, logger="weakrect"):
        assert [s.name for s in sequences.discover_sequences(root)] == ["seqA"]
    assert f"skipped {out}: weakrect's own output (its .weakrect-run.json)" in caplog.text
    assert f"skipped {root / 'exported'}: weakrect's own output (its export.json)" in caplog.text
    before = pairs_of(out)
    again = runner.invoke(main, ["preprocess", str(root), str(out), *FAST_ARGS])
    assert again.exit_code == 0, again.output
    assert pairs_of(out) == before
    with pytest.raises(InputError, match="is weakrect's own output"):  # a dataset passed as INPUT
        sequences.discover_sequences(out)


def test_twelve_bit_data_in_16_bit_pngs_is_named_before_any_work(small_synthetic, tmp_path, caplog):
    """A raw sensor's 12-bit values in 16-bit PNGs decode at most 15 of 255 (16-bit frames read as
    value / 256): every pair then fell to "too few matches" and the hint blamed the sampling. The
    plan now says what the frames are; full-range 16-bit frames (and 8-bit ones) pass silently."""
    from weakrect.preprocess import driver

    twelve = _frames_only(small_synthetic["dir"], tmp_path / "twelve", names=set())
    full = _frames_only(small_synthetic["dir"], tmp_path / "full", names=set())
    for f in sorted(small_synthetic["dir"].glob("frame-*.color.png")):
        image = cv2.imread(str(f)).astype(np.uint16)
        cv2.imwrite(str(twelve / f.name), image * 16)  # 0..4080
        cv2.imwrite(str(full / f.name), image * 257)  # 0..65535
    decoded = frames.read_frame(next(twelve.glob("*.png")))
    assert decoded.dtype == np.uint8 and decoded.max() <= 15  # what the warning is about
    with caplog.at_level(logging.WARNING, logger="weakrect"):
        driver.plan_sequences(sequences.discover_sequences(full), 1)
        assert "16-bit" not in caplog.text
        driver.plan_sequences(sequences.discover_sequences(twelve), 1)
    assert "twelve: its frames are 16-bit PNGs whose values stay below 4096" in caplog.text
    assert re.search(r"at most \d+ of 255", caplog.text) and re.search(
        r"\(frame-000000.color.png: at most \d+\)", caplog.text
    )


def test_a_stats_record_among_frames_leaves_them_a_sequence(small_synthetic, tmp_path):
    """`weakrect stats FRAMES --out FRAMES` writes stats.json and stats.png among the frames: that
    folder stays a sequence; a folder holding only a stats record and its plot is weakrect's output."""
    import json

    seq = _frames_only(small_synthetic["dir"], tmp_path / "room")
    (seq / "stats.json").write_text(json.dumps({"flow_unit": "source px"}))
    assert sequences.weakrect_output(seq) is None
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "stats.json").write_text(json.dumps({"flow_unit": "source px"}))
    shutil.copy(next(seq.glob("*.color.png")), plots / "stats.png")
    assert sequences.weakrect_output(plots) == "stats.json"
    assert [s.name for s in sequences.discover_sequences(tmp_path)] == ["room"]
