"""SurgAtt-format reader and synthetic generator on a generated mini data set."""

from __future__ import annotations

import numpy as np
import pytest

from perception.data.arrays import load_split
from perception.data.surgatt import (
    CorruptedFrameWarning,
    SurgAttDataset,
    clip_starts,
    read_label,
    streaming_segments,
)
from perception.data.synthetic import SyntheticConfig, render_video, write_split
from perception.errors import CorruptedImage, DatasetError

CFG = SyntheticConfig(width=96, height=64, frames_min=12, frames_max=16)


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    root = tmp_path_factory.mktemp("surgatt")
    write_split(root, "train", 2, seed=7, cfg=CFG)
    write_split(root, "val", 1, seed=7, cfg=CFG)
    return root


def test_generator_is_deterministic_and_seed_dependent():
    a, b, c = render_video(5, CFG), render_video(5, CFG), render_video(6, CFG)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert a.frames.shape[1:] == (64, 96, 3) and a.frames.dtype == np.uint8
    assert a.frames.shape != c.frames.shape or not np.array_equal(a.frames, c.frames)


def test_boxes_inside_frame_and_follow_active_instrument():
    v = render_video(11, SyntheticConfig(frames_min=200, frames_max=200))
    cx, cy, w, h = v.boxes.T
    assert np.all((w > 0) & (h > 0))
    assert np.all(cx - w / 2 >= -1e-9) and np.all(cx + w / 2 <= 1 + 1e-9)
    assert np.all(cy - h / 2 >= -1e-9) and np.all(cy + h / 2 <= 1 + 1e-9)
    # the box moves smoothly except where the active instrument switches
    jump = np.hypot(np.diff(cx), np.diff(cy))
    switch = np.diff(v.active) != 0
    assert jump[~switch].max() < 0.1


def test_layout_and_reader(mini):
    ds = SurgAttDataset(mini, "train")
    assert [v.name for v in ds.videos] == ["synth_train_000", "synth_train_001"]
    v = ds.videos[0]
    assert [f.index for f in v.frames] == list(range(len(v)))
    frame = v.frames[3]
    assert frame.image_path == mini / "images" / "train" / v.name / f"{v.name}_frame_0003.jpg"
    assert frame.label_path == mini / "labels" / "train" / v.name / f"{v.name}_frame_0003.txt"
    cls, *box = frame.label_path.read_text().split()
    assert cls == "0" and frame.box == pytest.approx(tuple(float(b) for b in box))


def test_reader_orders_by_frame_number_and_reads_first_line(tmp_path):
    vdir = tmp_path / "images" / "val" / "vid"
    ldir = tmp_path / "labels" / "val" / "vid"
    vdir.mkdir(parents=True)
    ldir.mkdir(parents=True)
    img = render_video(1, CFG).frames[0]
    import cv2

    for n in (10, 2, 33):
        cv2.imwrite(str(vdir / f"case_frame_{n:04d}.jpg"), img)
    (ldir / "case_frame_0002.txt").write_text("0 0.5 0.5 0.2 0.1\n1 0.1 0.1 0.1 0.1\n")
    (ldir / "case_frame_0010.txt").write_text("")
    ds = SurgAttDataset(tmp_path, "val")
    frames = ds.videos[0].frames
    assert [f.index for f in frames] == [2, 10, 33]
    assert frames[0].box == (0.5, 0.5, 0.2, 0.1)
    assert frames[1].box is None and frames[2].box is None  # empty and missing label


def test_corrupted_image_is_skipped_with_warning(mini, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(mini, root)
    vdir = root / "images" / "train" / "synth_train_000"
    bad = vdir / "synth_train_000_frame_0004.jpg"
    bad.write_bytes(b"\xff\xd8 not really a jpeg")
    ds = SurgAttDataset(root, "train")
    with pytest.warns(CorruptedFrameWarning, match="synth_train_000_frame_0004.jpg"):
        frames, kept = ds.load_video(ds.videos[0])
    assert len(frames) == len(ds.videos[0]) - 1
    assert 4 not in [f.index for f in kept.frames]
    with pytest.warns(CorruptedFrameWarning):
        checked = SurgAttDataset(root, "train", check_images=True)
    assert len(checked.videos[0]) == len(ds.videos[0]) - 1
    from perception.data.surgatt import read_image

    with pytest.raises(CorruptedImage, match="frame_0004"):
        read_image(bad)


def test_bad_layout_and_labels(tmp_path, mini):
    with pytest.raises(DatasetError, match=r"splits found: \['train', 'val'\]"):
        SurgAttDataset(mini, "test")
    lbl = tmp_path / "x.txt"
    lbl.write_text("0 0.5 0.5\n")
    with pytest.raises(DatasetError, match="cls cx cy w h"):
        read_label(lbl)
    lbl.write_text("0 0.5 0.5 -0.1 0.2\n")
    with pytest.raises(DatasetError, match="w, h > 0"):
        read_label(lbl)


def test_clips_and_segments():
    assert clip_starts(10, 4, 3) == [0, 3, 6]
    assert clip_starts(11, 4, 3) == [0, 3, 6, 7]
    assert clip_starts(3, 4, 1) == []
    segs = streaming_segments(10, 4)
    assert segs == [(0, 4), (4, 8), (8, 10)]
    assert sum(b - a for a, b in segs) == 10


def test_load_split_maps_boxes_into_letterboxed_input(mini):
    videos, originals = load_split(mini, "val", 48, keep_frames=True)
    v = videos[0]
    assert v.images.shape[1:] == (48, 48, 3) and v.valid.all()
    # 96 x 64 frame into 48: scale 0.5, vertical padding 8 px
    ds = SurgAttDataset(mini, "val")
    cx, cy, w, h = ds.videos[0].frames[0].box
    assert v.centers[0] == pytest.approx([cx * 96 * 0.5 / 48, (cy * 64 * 0.5 + 8) / 48])
    assert v.sizes[0] == pytest.approx([w * 96 * 0.5 / 48, h * 64 * 0.5 / 48])
    assert len(originals[0]) == len(v) and originals[0][0].shape == (64, 96, 3)
