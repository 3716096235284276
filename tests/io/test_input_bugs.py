"""Input bugs of issue 11: EXIF orientation, a video's identity, resume without decoding, the int8 matcher
decided once, and the lock on OUTPUT."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import FAST, FAST_ARGS, pairs_of

from weakrect import hardware
from weakrect.cli import main
from weakrect.errors import ConfigError, InputError, MatcherUnavailableError, OutputBusyError
from weakrect.geometry import rotation_angle_deg
from weakrect.io import frames, video
from weakrect.preprocess import PreprocessConfig, driver, matching, output, preprocess

ROOT = Path(__file__).resolve().parents[2]


def _fast():
    return PreprocessConfig.from_dict(FAST)


# ---------------------------------------------------------------------------------------------
# 1. EXIF orientation


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """A JPEG with a minimal APP1 Exif segment (big-endian TIFF, IFD0 holding only Orientation) after SOI."""
    assert jpeg[:2] == b"\xff\xd8"
    entry = struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0)  # tag, SHORT, count 1, value, padding
    tiff = b"MM\x00\x2a" + struct.pack(">I", 8) + struct.pack(">H", 1) + entry + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


def test_exif_rotated_jpeg_decodes_in_the_sensor_frame(tmp_path):
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    plain = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    path = tmp_path / "phone.jpg"
    path.write_bytes(_with_exif_orientation(plain, 6))  # "rotate 90 CW to display"
    # the tag is real: OpenCV's default decode turns the image
    assert cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_COLOR).shape == (64, 48, 3)
    assert frames.image_size_from_header(path) == (64, 48)
    rgb = frames.read_frame(path)
    assert rgb.shape == (48, 64, 3)  # the header's size: the sensor's frame, where K belongs
    expected = cv2.cvtColor(cv2.imdecode(np.frombuffer(plain, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(rgb, expected)
    assert frames.read_frame_strict(path).shape == (48, 64, 3)


def test_exif_rotated_phone_sequence_is_paired_with_its_k(small_synthetic, tmp_path):
    """Every frame tagged "rotate 90" (a phone held upright): no "mixed sizes", and poses estimated
    with the sequence's K match the ground truth."""
    seq = tmp_path / "phone"
    seq.mkdir()
    for png in sorted(small_synthetic["dir"].glob("*.color.png")):
        jpeg = cv2.imencode(".jpg", cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        (seq / png.name.replace(".png", ".jpg")).write_bytes(_with_exif_orientation(jpeg, 6))
    shutil.copy(small_synthetic["dir"] / "camera-intrinsics.txt", seq)
    manifest = preprocess(seq, tmp_path / "ds", _fast())
    entry = manifest["sequences"][0]
    assert entry["image_size"] == [320, 240] and manifest["num_pairs"] >= 5
    poses = small_synthetic["poses"]
    for f0, f1, _, R in pairs_of(tmp_path / "ds"):
        R = np.frombuffer(R).reshape(3, 3)
        i, j = (int(f.split("-")[1].split(".")[0]) for f in (f0, f1))
        R_gt = (np.linalg.inv(poses[j]) @ poses[i])[:3, :3]
        assert rotation_angle_deg(R @ R_gt.T) < 1.0


# ---------------------------------------------------------------------------------------------
# Videos: fingerprint, record, frame count


def _write_video(path: Path, images: list[np.ndarray], size=(320, 240)) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, size)
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write mp4")
    for image in images:
        writer.write(image)
    writer.release()
    return path


@pytest.fixture
def clip(small_synthetic, tmp_path) -> Path:
    images = [cv2.imread(str(p)) for p in sorted(small_synthetic["dir"].glob("*.color.png"))]
    shutil.copy(small_synthetic["dir"] / "camera-intrinsics.txt", tmp_path / "clip.cam.txt")
    return _write_video(tmp_path / "clip.mp4", images)


def _with_rotation_metadata(path: Path) -> Path:
    """Mark an mp4's video track "rotate 90 to display" (a phone held upright): the track header's
    display matrix, which FFmpeg reports as the stream's rotation."""
    data = bytearray(path.read_bytes())
    box = data.find(b"tkhd") - 4
    assert data[box + 8] == 0  # version 0: the matrix is 40 bytes after the box's type
    matrix = box + 48
    assert struct.unpack(">9i", data[matrix : matrix + 36]) == (1 << 16, 0, 0, 0, 1 << 16, 0, 0, 0, 1 << 30)
    data[matrix : matrix + 36] = struct.pack(">9i", 0, 1 << 16, 0, -(1 << 16), 0, 0, 0, 0, 1 << 30)
    path.write_bytes(bytes(data))
    return path


def test_rotation_tagged_video_decodes_in_the_sensor_frame(clip, small_synthetic, tmp_path):
    """As EXIF orientation: a video's rotation metadata is not applied (OpenCV applies it by
    default), so its frames keep the size K was calibrated in, and its poses match the truth."""
    plain = video.video_fingerprint(clip)
    assert "rotation_metadata" not in plain  # an untagged video's identity is what it was
    _with_rotation_metadata(clip)
    # a tagged one's says so: a dataset made from its turned frames before is not reused
    assert video.video_fingerprint(clip)["rotation_metadata"] == 90
    cap = cv2.VideoCapture(str(clip))
    ok, turned = cap.read()
    assert ok and cap.get(cv2.CAP_PROP_ORIENTATION_META) == 90 and turned.shape == (320, 240, 3)  # the tag is real
    cap.release()
    assert video.probe_video_size(clip) == (320, 240)
    first = next(video.iter_video_frames(clip, 1))[1]
    assert first.shape == (240, 320, 3)
    manifest = preprocess(tmp_path, tmp_path / "ds", _fast())
    assert manifest["sequences"][0]["image_size"] == [320, 240] and manifest["num_pairs"] >= 3
    poses = small_synthetic["poses"]
    for f0, f1, _, R in pairs_of(tmp_path / "ds"):
        i, j = (10 * int(f) for f in (f0, f1))  # video frame n is the sequence's key frame 10 n
        R_gt = (np.linalg.inv(poses[j]) @ poses[i])[:3, :3]
        assert rotation_angle_deg(np.frombuffer(R).reshape(3, 3) @ R_gt.T) < 1.0


def _mjpg_with_a_damaged_frame(path: Path, frames: int, damaged: int) -> None:
    """An MJPG AVI of ``frames`` frames whose frame ``damaged`` has its JPEG header zeroed."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(frames):
        image = np.full((120, 160, 3), (i * 5) % 255, np.uint8)
        cv2.putText(image, str(i), (10, 60), 0, 1, (255, 255, 255), 2)
        writer.write(image)
    writer.release()
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data) - 2) if data[i : i + 3] == b"\xff\xd8\xff"]
    assert len(starts) == frames
    data[starts[damaged] : starts[damaged] + 200] = bytes(200)
    path.write_bytes(bytes(data))


def test_a_video_is_read_past_a_damaged_frame_and_a_truncated_one_says_so(tmp_path, caplog):
    """OpenCV decodes the frames after a damaged one: they are kept, the damaged key frame is named
    as corrupt (warned, recorded for the manifest), and a file cut short is warned about with the
    frame count its container gives (it ended the scan without a word before)."""
    clip = tmp_path / "clip.avi"
    _mjpg_with_a_damaged_frame(clip, 40, 20)
    with caplog.at_level("WARNING", logger="weakrect"):
        assert [i for i, _ in video.iter_video_frames(clip, 5)] == [0, 5, 10, 15, 25, 30, 35]
    assert "1 unreadable frame(s) skipped: 20" in caplog.text
    record = tmp_path / "record.json"
    names, count = video.cache_key_frames(clip, 5, (160, 120), tmp_path / "cache", record=record)
    assert count == 40 and "000020" not in names and "000035" in names
    assert video.recorded_unreadable(record) == ["000020"]

    caplog.clear()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(clip.read_bytes()[: int(0.6 * clip.stat().st_size)])
    with caplog.at_level("WARNING", logger="weakrect"):
        last = max(i for i, _ in video.iter_video_frames(cut, 1))
    assert 10 < last < 39 and f"decoding ended at frame {last + 1} of the 40 its container gives" in caplog.text


def test_videos_in_folders_named_like_depth_ones_and_other_containers_are_sequences(tmp_path):
    """A phone user's ``normal/`` or ``labels/`` folder of clips is not a depth map's folder: its
    videos are sequences (they were skipped without a word), its images still are not frames, nor is
    a video named as depth; .3gp, .webm and .MTS clips, which OpenCV decodes, are videos too."""
    from weakrect.io.sequences import walk_sequences

    for rel in (
        "normal/a.mp4",
        "labels/day1/b.MOV",
        "depth/0001.png",
        "depth/depth.mp4",
        "rgb/0001.png",
        "c.3gp",
        "d.webm",
        "e.MTS",
        ".hidden/f.mp4",
    ):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    found = {p.relative_to(tmp_path).as_posix(): kind for p, kind in walk_sequences(tmp_path)}
    assert found == {
        "rgb": "frames",
        "c.3gp": "video",
        "d.webm": "video",
        "e.MTS": "video",
        "normal/a.mp4": "video",
        "labels/day1/b.MOV": "video",
    }


def test_video_fingerprint_sees_size_mtime_and_content(tmp_path):
    a, b = tmp_path / "a.mp4", tmp_path / "b.mp4"
    data = bytes(np.random.default_rng(1).integers(0, 256, 3 * video.FINGERPRINT_CHUNK, dtype=np.uint8))
    a.write_bytes(data)
    b.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))  # same size, one byte of the tail differs
    stat = a.stat()
    os.utime(b, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # same modification time too
    fa, fb = video.video_fingerprint(a), video.video_fingerprint(b)
    assert fa["size"] == fb["size"] and fa["mtime_ns"] == fb["mtime_ns"] and fa["sha256"] != fb["sha256"]
    assert video.video_fingerprint(a) == fa
    os.utime(a, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert video.video_fingerprint(a)["mtime_ns"] != fa["mtime_ns"]


def test_another_video_at_the_same_path_is_not_taken_for_the_old_one(clip, small_synthetic, tmp_path):
    out = tmp_path / "ds"
    preprocess(clip, out, _fast())
    first = pairs_of(out)
    # the same path, the same size of frames and number of them, other content (the frames reversed)
    images = [cv2.imread(str(p)) for p in sorted(small_synthetic["dir"].glob("*.color.png"))][::-1]
    _write_video(clip, images)
    with pytest.raises(ConfigError, match="--overwrite") as refused:
        preprocess(clip, out, _fast())
    assert f"sequence {clip.name}: its video changed" in str(refused.value)
    preprocess(clip, out, _fast(), overwrite=True)
    # the same bytes copied again (a new modification time): refused, saying that only the time changed
    os.utime(clip, ns=(clip.stat().st_atime_ns, clip.stat().st_mtime_ns + 10**9))
    with pytest.raises(ConfigError, match="its video's modification time only"):
        preprocess(clip, out, _fast())
    preprocess(clip, out, _fast(), overwrite=True)
    # another setting: named, with both values
    other = PreprocessConfig.from_dict({**FAST, "matching": {"ratio": 0.7}})
    with pytest.raises(ConfigError, match=r"matching\.ratio 0\.8 -> 0\.7"):
        preprocess(clip, out, other)
    fresh = tmp_path / "fresh"
    preprocess(clip, fresh, _fast())
    assert pairs_of(out) == pairs_of(fresh) != first  # the new video's pairs, none of the old one's


def test_frames_replaced_under_the_same_names_are_not_taken_for_the_old_ones(small_synthetic, tmp_path):
    """Frames re-extracted into the same folder under the same names (other content, here the
    sequence reversed) make another dataset: refused without --overwrite, as a replaced video is."""
    seq = tmp_path / "seq"
    shutil.copytree(small_synthetic["dir"], seq)
    out = tmp_path / "ds"
    preprocess(seq, out, _fast())
    first = pairs_of(out)
    preprocess(seq, out, _fast())  # untouched frames: every shard reused
    assert pairs_of(out) == first
    names = sorted(p.name for p in seq.glob("*.color.png"))
    data = [(seq / n).read_bytes() for n in names]
    for name, content in zip(names, data[::-1]):
        (seq / name).write_bytes(content)
    with pytest.raises(ConfigError, match="--overwrite") as refused:
        preprocess(seq, out, _fast())
    assert "sequence seq: its frames on disk" in str(refused.value)
    preprocess(seq, out, _fast(), overwrite=True)
    assert pairs_of(out) != first


def test_key_frame_cache_counts_every_frame_and_records_it(small_synthetic, tmp_path):
    src = [cv2.imread(str(p)) for p in sorted(small_synthetic["dir"].glob("*.color.png"))]
    clip = _write_video(tmp_path / "long.mp4", [src[i % len(src)] for i in range(13)])
    record = tmp_path / "state" / "long.json"
    names, count = video.cache_key_frames(clip, 5, (320, 240), tmp_path / "cache", record=record)
    assert names == ["000000", "000005", "000010"]
    assert count == 13  # every frame, not only up to the last key frame (11)
    assert video.read_key_frame_record(record, clip, 5) == (names, 13)
    assert video.read_key_frame_record(record, clip, 4) is None  # another --every
    _write_video(clip, src)  # another video at the same path
    assert video.read_key_frame_record(record, clip, 5) is None


def test_rerun_of_a_finished_video_run_decodes_nothing(clip, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    first = preprocess(clip, out, _fast())
    assert first["sequences"][0]["frames"] == 6
    stored = pairs_of(out)
    reads = []
    real = cv2.VideoCapture

    class CountingCapture:
        def __init__(self, *args):
            self._cap = real(*args)

        def read(self, *args):
            ok, frame = self._cap.read(*args)
            reads.append(ok)
            return ok, frame

        def __getattr__(self, name):
            return getattr(self._cap, name)

    monkeypatch.setattr(cv2, "VideoCapture", CountingCapture)
    second = preprocess(clip, out, _fast())
    assert sum(reads) <= 1  # at most the first frame, the input check before anything is written
    for key in ("frames", "key_frames", "candidate_pairs", "kept_pairs", "image_size"):
        assert second["sequences"][0][key] == first["sequences"][0][key]
    assert pairs_of(out) == stored  # every shard reused as it was
    # a damaged shard is redone, which needs the key frames: the video is decoded again
    victim = sorted((out / "shards").glob("*.h5"))[0]
    victim.write_bytes(b"garbage")
    reads.clear()
    third = preprocess(clip, out, _fast())
    assert sum(reads) >= 6 and third["num_pairs"] == first["num_pairs"]


# ---------------------------------------------------------------------------------------------
# 4. The accelerated matchers: decided once, in the main process


@pytest.fixture
def no_engines(monkeypatch):
    monkeypatch.setattr(
        matching,
        "_ENGINES",
        {"int8": (None, "simulated: no oneDNN int8 kernels"), "bf16": (None, "simulated: no MKL bf16 product")},
    )


@pytest.mark.parametrize("name", ["bf16", "int8"])
def test_explicit_engine_that_cannot_run_is_refused_before_work(name, no_engines, small_synthetic, tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(MatcherUnavailableError, match=name):
        preprocess(small_synthetic["dir"], out, _fast(), matcher=name, backend="sequential")
    assert not list(out.glob("shards/*.h5")) and not (out / "manifest.json").exists()
    r = CliRunner().invoke(
        main,
        ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds2"), *FAST_ARGS, "--matcher", name],
    )
    assert r.exit_code == 2 and "simulated: no" in r.output and "float32" in r.output


def test_auto_records_the_engine_it_used(no_engines, small_synthetic, tmp_path, monkeypatch):
    # long enough for either engine, were it there
    monkeypatch.setattr(driver, "AUTO_MIN_PAIRS_PER_WORKER", {"bf16": 0, "int8": 0})
    manifest = preprocess(small_synthetic["dir"], tmp_path / "ds", _fast(), matcher="auto", backend="sequential")
    assert manifest["options"]["matcher"] == "float32" and manifest["num_pairs"] > 0


def test_auto_prefers_bf16_and_takes_int8_without_it(monkeypatch):
    monkeypatch.setattr(driver, "AUTO_MIN_PAIRS_PER_WORKER", {"bf16": 10, "int8": 20})
    present = object()
    config = PreprocessConfig.from_dict({**FAST, "execution": {"jobs": 1, "matcher": "auto"}})
    amx = {"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8"}
    intel, amd = "GenuineIntel", "AuthenticAMD"
    for vendor, flags, available, pairs, expected in (
        (intel, amx, {"bf16", "int8"}, 100, "bf16"),
        (intel, amx, {"int8"}, 100, "int8"),
        (intel, amx, {"int8"}, 15, "float32"),  # too short to repay loading int8
        (intel, amx, {"bf16", "int8"}, 5, "float32"),
        (intel, amx, set(), 100, "float32"),
        (intel, {"avx2", "avx512f", "avx512_bf16"}, {"bf16", "int8"}, 100, "bf16"),
        # an AVX2 CPU (AMD EPYC here) runs both engines emulated, slower than float32
        (amd, {"avx", "avx2", "fma"}, {"bf16", "int8"}, 100, "float32"),
        (amd, {"avx2", "avx_vnni"}, {"bf16", "int8"}, 100, "int8"),
        # MKL does not accelerate bf16 on an AMD CPU with AVX-512 BF16 (slower than float32 there);
        # oneDNN's int8 product is native on it
        (amd, {"avx2", "avx512f", "avx512_bf16", "avx512_vnni"}, {"bf16", "int8"}, 100, "int8"),
        (amd, {"avx2", "avx512f", "avx512_bf16"}, {"bf16", "int8"}, 100, "float32"),
    ):
        monkeypatch.setattr(hardware, "cpu_flags", lambda flags=flags: frozenset(flags))
        monkeypatch.setattr(hardware, "cpu_vendor", lambda vendor=vendor: vendor)
        monkeypatch.setattr(
            matching, "_ENGINES", {n: (present if n in available else None, "x") for n in ("bf16", "int8")}
        )
        got = driver._choose_matcher(config, pairs)
        assert got == expected, (vendor, flags, available, pairs)


_CPUINFO = """processor\t: 0
vendor_id\t: {vendor}
cpu family\t: {family}
model name\t: {model}
flags\t\t: fpu sse2 avx2 {flags}

processor\t: 1
vendor_id\t: {vendor}
flags\t\t: fpu sse2
"""


def test_cpuinfo_gives_the_first_processors_vendor_and_flags(monkeypatch):
    """/proc/cpuinfo as Linux writes it (tabs before the colons, one block a processor): the bf16
    engine counts as native on an Intel CPU with the flags, not on an AMD one with the same flags."""
    for vendor, family, model, flags, mkl_bf16, int8 in (
        ("GenuineIntel", 6, "Intel(R) Xeon(R) Platinum 8488C", "avx512f avx512_bf16 amx_bf16 amx_int8", True, True),
        ("AuthenticAMD", 26, "AMD EPYC 9R45", "avx512f avx512_bf16 avx512_vnni", False, True),
        ("AuthenticAMD", 23, "AMD EPYC 7R32", "fma", False, False),
    ):
        text = _CPUINFO.format(vendor=vendor, family=family, model=model, flags=flags)
        fields = hardware.parse_cpuinfo("\n" + text)
        assert fields["vendor_id"] == vendor and fields["model name"] == model
        assert set(fields["flags"].split()) == {"fpu", "sse2", "avx2", *flags.split()}
        monkeypatch.setattr(hardware, "_cpuinfo", lambda fields=fields: fields)
        assert hardware.cpu_vendor() == vendor
        assert hardware.cpu_has_native_bf16() == ("avx512_bf16" in flags)  # oneDNN: by instruction set
        assert hardware.mkl_has_native_bf16() == mkl_bf16
        assert hardware.cpu_has_native_int8() == int8
    assert hardware.parse_cpuinfo("") == {}


@pytest.mark.parametrize("name", ["bf16", "int8"])
def test_a_worker_never_falls_back_from_an_engine(name, no_engines):
    rng = np.random.default_rng(0)
    d = rng.integers(0, 256, (50, 128)).astype(np.float32)
    f = matching.Features(np.zeros((50, 2), np.float32), d, *(np.zeros(50, np.float32),) * 3, (10, 10))
    assert len(matching.ratio_test_matches(f, f, 0.8, "float32")) == 50
    with pytest.raises(MatcherUnavailableError):
        matching.ratio_test_matches(f, f, 0.8, name)


# ---------------------------------------------------------------------------------------------
# 7. One run at a time in an OUTPUT

_HOLDER = """
import json, sys
from weakrect.preprocess import PreprocessConfig, preprocess

def progress(event, **info):
    if event == "unit":
        print("working", flush=True)
        sys.stdin.readline()  # hold the run here until the test closes stdin

preprocess(sys.argv[1], sys.argv[2], PreprocessConfig.from_dict(json.loads(sys.argv[3])), progress=progress)
"""


def test_a_second_run_into_a_busy_output_is_refused(small_synthetic, tmp_path):
    out = tmp_path / "ds"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(small_synthetic["dir"]), str(out), json.dumps(FAST)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert holder.stdout.readline().strip() == "working"  # the first run is inside OUTPUT now
        with pytest.raises(OutputBusyError, match=f"pid {holder.pid}"):
            preprocess(small_synthetic["dir"], out, _fast())
        r = CliRunner().invoke(main, ["preprocess", str(small_synthetic["dir"]), str(out), *FAST_ARGS])
        assert r.exit_code == 2 and "in use by another weakrect run" in r.output and f"pid {holder.pid}" in r.output
    finally:
        holder.stdin.close()
        holder.wait()
    assert holder.returncode == 0
    manifest = preprocess(small_synthetic["dir"], out, _fast())  # the lock went with the first run
    assert manifest["num_pairs"] > 0


def test_the_lock_is_released_when_a_run_fails(small_synthetic, tmp_path):
    out = tmp_path / "ds"

    def fail(event, **info):
        if event == "unit":
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        preprocess(small_synthetic["dir"], out, _fast(), progress=fail)
    lock = output.acquire_lock(out)  # nobody holds it any more
    lock.release()
    held = output.acquire_lock(out)
    with pytest.raises(OutputBusyError, match=f"pid {os.getpid()}"):
        output.acquire_lock(out)  # a lock that is really held is not taken twice, not even by its own process
    held.release()


def test_intrinsics_for_another_image_size_are_refused(small_synthetic, tmp_path, caplog):
    """A K whose principal point lies outside the frames (a 1920x1080 calibration for 320x240 frames)
    is refused before anything is written, naming each sequence; it stored pairs with the wrong
    geometry before. --intrinsics replacing sequences' own files says so."""
    import weakrect
    from weakrect.errors import InputError

    phone = "1500,1500,960,540"
    runner = CliRunner()
    with caplog.at_level("WARNING", logger="weakrect"):
        r = runner.invoke(
            main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), "--intrinsics", phone]
        )
    assert r.exit_code == 2 and "principal point (960, 540) outside the 320x240 frames" in r.output, r.output
    assert not (tmp_path / "ds").exists()
    assert "--intrinsics replaces the intrinsics file of 1 sequence(s)" in caplog.text
    image = frames.read_frame(sorted(small_synthetic["dir"].glob("*.color.png"))[0])
    K = np.array([[1500.0, 0, 960], [0, 1500, 540], [0, 0, 1]])
    with pytest.raises(InputError, match="K is for another image size"):
        weakrect.rectify_pair(image, image, K)


def test_a_k_at_the_centre_of_another_size_or_orientation_is_refused(small_synthetic, tmp_path, caplog):
    """A principal point inside the frames but far from their centre, at the centre of a scaled size (a
    calibration at half the size) or of the frames turned by 90 deg (a phone's upright calibration of a
    video decoded as its camera wrote it), is refused as a K for another size; far off and fitting no
    other size, it is warned about; a real camera's K (a few px off the centre) passes."""
    from weakrect.io.intrinsics import principal_point_outside

    K = small_synthetic["K"]
    w, h = 320, 240
    half = np.diag([0.5, 0.5, 1.0]) @ K
    turned = np.array([[K[1, 1], 0, (h - 1) / 2], [0, K[0, 0], (w - 1) / 2], [0, 0, 1]])
    assert "at the centre of 160x120 ones (0.5 times their size)" in principal_point_outside(half, (w, h))
    assert "(the frames turned by 90 deg)" in principal_point_outside(turned, (w, h))
    kitti = np.array([[718.9, 0, 607.2], [0, 718.9, 185.2], [0, 0, 1]])  # KITTI odometry's camera 2
    assert principal_point_outside(kitti, (1241, 376)) is None
    assert principal_point_outside(K, (w, h)) is None
    runner = CliRunner()
    fx, fy, cx, cy = half[0, 0], half[1, 1], half[0, 2], half[1, 2]
    r = runner.invoke(
        main, ["preprocess", str(small_synthetic["dir"]), str(tmp_path / "ds"), "--intrinsics", f"{fx},{fy},{cx},{cy}"]
    )
    assert r.exit_code == 2 and "intrinsics for another image size" in r.output and "160x120" in r.output, r.output
    assert not (tmp_path / "ds").exists()
    off = K.copy()
    off[0, 2] += 0.2 * w  # 20 % off the centre, fitting no other size: warned about, not refused
    sequence = SimpleNamespace(K=off, name="s", intrinsics_source="cam.txt")
    with caplog.at_level("WARNING", logger="weakrect"):
        driver._check_principal_points([driver.SequencePlan(sequence, [], [], 0, (w, h))])
    assert "lies 20 % from the centre of its 320x240 frames" in caplog.text


def test_a_kitti_odometry_sequence_takes_its_cameras_k_from_calib_txt(small_synthetic, tmp_path):
    """KITTI odometry ships frames in image_N/ and each camera's projection PN in calib.txt beside
    them, no cam.txt: preprocess takes K from line PN (its left 3x3), as stats does."""
    from weakrect.io.sequences import discover_sequences

    seq = tmp_path / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    for i, png in enumerate(sorted(small_synthetic["dir"].glob("*.color.png"))):
        shutil.copy(png, seq / "image_2" / f"{i:06d}.png")
    K = small_synthetic["K"]
    P = np.hstack([K, np.zeros((3, 1))])
    lines = [
        f"P{n}: " + " ".join(f"{v:.12e}" for v in (P + [[0, 0, 0, -386.0 * n], [0] * 4, [0] * 4]).ravel())
        for n in range(4)
    ]
    (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    found = discover_sequences(tmp_path / "sequences")
    assert [s.name for s in found] == ["00/image_2"]
    np.testing.assert_allclose(found[0].K, K)
    assert found[0].intrinsics_source.endswith("calib.txt (P2)")
    manifest = preprocess(tmp_path / "sequences", tmp_path / "ds", _fast())
    assert manifest["num_pairs"] >= 3
    poses = small_synthetic["poses"]
    for f0, f1, _, R in pairs_of(tmp_path / "ds"):
        i, j = (10 * int(Path(f).stem) for f in (f0, f1))  # frame n is the sequence's key frame 10 n
        R_gt = (np.linalg.inv(poses[j]) @ poses[i])[:3, :3]
        assert rotation_angle_deg(np.frombuffer(R).reshape(3, 3) @ R_gt.T) < 1.0
    (seq / "calib.txt").unlink()  # without it, the sequence has no intrinsics: named
    with pytest.raises(InputError, match="KITTI odometry image_N/"):
        discover_sequences(tmp_path / "sequences")


def test_time_stamped_frames_written_to_varying_precision_stay_in_time_order(tmp_path):
    """Names from str(float) time stamps (1305031102.1 beside 1305031102.0333333) sort by their value;
    numbered names still sort as numbers (frame2 before frame10)."""
    stamps = [1305031102 + i / 30 for i in range(40)]
    for t in stamps:
        cv2.imwrite(str(tmp_path / f"{t}.png"), np.zeros((4, 4, 3), np.uint8))
    assert frames.frame_names(tmp_path) == [f"{t}.png" for t in stamps]
    names = ["frame10.png", "frame2.png", "frame-000010.color.jpg", "frame-000009.color.jpg"]
    assert sorted(names, key=frames.natural_key) == [names[1], names[0], names[3], names[2]]


def test_scannets_4x4_intrinsics_give_their_3x3(tmp_path):
    from weakrect.io.intrinsics import load_intrinsics_file

    scannet = tmp_path / "intrinsic_color.txt"  # as ScanNet ships it
    scannet.write_text(
        "1169.621094 0.000000 646.295044 0.000000\n0.000000 1167.105103 489.927032 0.000000\n"
        "0.000000 0.000000 1.000000 0.000000\n0.000000 0.000000 0.000000 1.000000\n"
    )
    K = load_intrinsics_file(scannet)
    assert np.allclose(K, [[1169.621094, 0, 646.295044], [0, 1167.105103, 489.927032], [0, 0, 1]])
    pose = tmp_path / "pose.txt"  # a 4x4 that is not intrinsics (a camera pose)
    pose.write_text("1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match="last row and column"):
        load_intrinsics_file(pose)
    (tmp_path / "ten.txt").write_text(" ".join(["1"] * 10))
    with pytest.raises(InputError, match="found 10"):
        load_intrinsics_file(tmp_path / "ten.txt")
