"""BVH reading/writing: layouts, round trips, and one test per malformed-file case (message names file, reason, line)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from gesture_core import rotations as R
from gesture_core.bvh import parse_bvh_text, read_bvh, write_bvh
from gesture_core.errors import BVHError, InputFileError
from gesture_core.motion import Motion
from gesture_core.skeleton import Skeleton, zeggs

SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
  JOINT Leg
  {
    OFFSET 8 -5 0
    CHANNELS 3 Xrotation Yrotation Zrotation
  }
}
MOTION
Frames: 2
Frame Time: 0.0166667
1 90 3 0 0 0 90 0 0 0 0 0
0 91 0 0 0 0 0 0 0 10 20 30
"""


def random_motion(seed: int, frames: int = 20, skel: Skeleton | None = None) -> Motion:
    """Random but bounded local rotations on the ZeroEGGS rig with a wandering root."""
    rng = np.random.default_rng(seed)
    skel = skel or zeggs()
    e = rng.uniform(-70, 70, size=(frames, skel.n_joints, 3))
    e[:, 0] += rng.uniform(-180, 180, size=3)
    rot = R.euler_to_quat(e, "ZYX", degrees=True)
    root = np.cumsum(rng.normal(scale=2.0, size=(frames, 3)), axis=0) + [0, 95, 0]
    return Motion.from_root(skel, 60.0, root, rot)


def assert_same_motion(a: Motion, b: Motion, tol=1e-4):
    assert a.skeleton.names == b.skeleton.names
    np.testing.assert_array_equal(a.skeleton.parents, b.skeleton.parents)
    np.testing.assert_allclose(a.skeleton.offsets, b.skeleton.offsets, atol=tol)
    np.testing.assert_allclose(a.positions, b.positions, atol=tol)
    d = R.quat_mul(a.rotations, R.quat_conj(b.rotations))
    angle = 2 * np.arctan2(np.linalg.norm(d[..., 1:], axis=-1), np.abs(d[..., 0]))  # accurate near zero
    assert np.degrees(angle).max() < tol, np.degrees(angle).max()
    np.testing.assert_allclose(a.world()[1], b.world()[1], atol=50 * tol)
    assert a.fps == pytest.approx(b.fps, rel=1e-6)


def test_small_file_values():
    m = parse_bvh_text(SMALL, "small.bvh")
    s = m.skeleton
    assert s.names == ["Hips", "Spine", "Leg"]
    assert s.parents.tolist() == [-1, 0, 0]
    np.testing.assert_array_equal(s.offsets, [[0, 90, 0], [0, 10, 0], [8, -5, 0]])
    assert set(s.end_sites) == {1}
    np.testing.assert_array_equal(s.end_sites[1], [0, 5, 0])
    assert s.channels[2] == ("Xrotation", "Yrotation", "Zrotation")
    assert m.fps == 60.0 and m.n_frames == 2
    np.testing.assert_array_equal(m.positions[:, 0], [[1, 90, 3], [0, 91, 0]])
    np.testing.assert_array_equal(m.positions[:, 1:], np.broadcast_to(s.offsets[1:], (2, 2, 3)))
    # Spine Zrotation 90 in frame 0
    np.testing.assert_allclose(m.rotations[0, 1], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    # Leg X 10, Y 20, Z 30 listed as X Y Z: R = Rx @ Ry @ Rz
    want = R.euler_to_quat(np.array([10.0, 20.0, 30.0]), "XYZ", degrees=True)
    np.testing.assert_allclose(m.rotations[1, 2], want, atol=1e-12)
    # world position of the spine in frame 0: hips at (1, 90, 3), spine 10 cm up
    np.testing.assert_allclose(m.world()[1][0, 1], [1, 100, 3], atol=1e-12)


def test_crlf_tabs_and_extra_whitespace():
    text = SMALL.replace("  ", "\t \t").replace(" 0 ", "   0\t").replace("\n", "\r\n") + "\r\n\r\n"
    a = parse_bvh_text(SMALL)
    b = parse_bvh_text(text)
    assert_same_motion(a, b, 1e-12)


def test_braces_on_name_lines_and_lowercase_channels():
    text = SMALL.replace("ROOT Hips\n{", "ROOT Hips {").replace(
        "Xrotation Yrotation Zrotation", "xrotation yrotation zrotation"
    )
    m = parse_bvh_text(text)
    assert m.skeleton.channels[2] == ("Xrotation", "Yrotation", "Zrotation")
    assert_same_motion(parse_bvh_text(SMALL), m, 1e-12)


@pytest.mark.parametrize(
    "frame_time, fps", [("0.0333333", 30.0), ("0.01", 100.0), ("0.0123", 1 / 0.0123), ("0.008333", 120.0)]
)
def test_frame_time(frame_time, fps):
    m = parse_bvh_text(SMALL.replace("0.0166667", frame_time))
    assert m.fps == pytest.approx(fps, rel=1e-9)


ODD = """HIERARCHY
ROOT root
{
\tOFFSET 1 2 3
\tCHANNELS 6 Zposition Xrotation Xposition Zrotation Yposition Yrotation
\tJOINT a
\t{
\t\tOFFSET 0 4 0
\t\tCHANNELS 6 Yrotation Xrotation Zrotation Xposition Yposition Zposition
\t\tJOINT b
\t\t{
\t\t\tOFFSET 0 0 5
\t\t\tCHANNELS 0
\t\t\tJOINT c
\t\t\t{
\t\t\t\tOFFSET 1 0 0
\t\t\t\tCHANNELS 2 Yrotation Xrotation
\t\t\t\tEnd Site
\t\t\t\t{
\t\t\t\t\tOFFSET 0 0 1
\t\t\t\t}
\t\t\t}
\t\t}
\t}
\tJOINT d
\t{
\t\tOFFSET 0 -1 0
\t\tCHANNELS 3 Yrotation Zrotation Xrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -2 0
\t\t}
\t}
}
MOTION
Frames: 3
Frame Time: 0.04
"""


def test_odd_channel_orders_and_translation_channels():
    rng = np.random.default_rng(5)
    rows = rng.uniform(-80, 80, size=(3, 6 + 6 + 0 + 2 + 3))
    m = parse_bvh_text(ODD + "\n".join(" ".join(f"{v:.6f}" for v in r) for r in rows) + "\n", "odd.bvh")
    assert m.fps == 25.0
    s = m.skeleton
    assert s.names == ["root", "a", "b", "c", "d"] and s.parents.tolist() == [-1, 0, 1, 2, 0]
    assert sorted(s.end_sites) == [3, 4]
    r = np.round(rows, 6)
    # root: positions from columns 2 (X), 4 (Y), 0 (Z); rotation X, Z, Y in that order
    np.testing.assert_allclose(m.positions[:, 0], r[:, [2, 4, 0]], atol=1e-12)
    np.testing.assert_allclose(m.rotations[:, 0], R.euler_to_quat(r[:, [1, 3, 5]], "XZY", degrees=True), atol=1e-12)
    # a: rotation channels YXZ, then animated local translation
    np.testing.assert_allclose(m.rotations[:, 1], R.euler_to_quat(r[:, 6:9], "YXZ", degrees=True), atol=1e-12)
    np.testing.assert_allclose(m.positions[:, 1], r[:, 9:12], atol=1e-12)
    # b: no channels, rest offset and identity
    np.testing.assert_array_equal(m.positions[:, 2], np.broadcast_to([0, 0, 5], (3, 3)))
    np.testing.assert_array_equal(m.rotations[:, 2], np.broadcast_to([1, 0, 0, 0], (3, 4)))
    # c: two rotation channels, Y then X
    want_c = R.euler_to_quat(np.stack([r[:, 12], r[:, 13], 0 * r[:, 13]], -1), "YXZ", degrees=True)
    np.testing.assert_allclose(m.rotations[:, 3], want_c, atol=1e-12)
    np.testing.assert_allclose(m.rotations[:, 4], R.euler_to_quat(r[:, 14:17], "YZX", degrees=True), atol=1e-12)


def test_odd_layout_round_trip_keeps_layout(tmp_path):
    rng = np.random.default_rng(6)
    rows = rng.uniform(-80, 80, size=(3, 17))
    rows[:, 12:14] = 0  # the 2-channel joint cannot be written back; give it no rotation
    text = ODD.replace("CHANNELS 2 Yrotation Xrotation", "CHANNELS 3 Yrotation Xrotation Zrotation")
    rows = np.concatenate([rows[:, :14], rng.uniform(-80, 80, size=(3, 1)), rows[:, 14:]], axis=1)
    m = parse_bvh_text(text + "\n".join(" ".join(f"{v:.6f}" for v in r) for r in rows) + "\n")
    write_bvh(m, tmp_path / "odd.bvh")
    written = (tmp_path / "odd.bvh").read_text()
    assert "CHANNELS 6 Zposition Xrotation Xposition Zrotation Yposition Yrotation" in written
    assert "CHANNELS 0" in written and written.count("End Site") == 2
    m2 = read_bvh(tmp_path / "odd.bvh")
    assert m2.skeleton.channels == m.skeleton.channels
    assert m2.skeleton.end_sites.keys() == m.skeleton.end_sites.keys()
    assert_same_motion(m, m2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_round_trip_generated_zeggs(tmp_path, seed):
    m = random_motion(seed)
    p = tmp_path / "gen.bvh"
    write_bvh(m, p)
    m2 = read_bvh(p)
    assert m2.skeleton.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert all(c == ("Zrotation", "Yrotation", "Xrotation") for c in m2.skeleton.channels[1:])
    assert m2.fps == 60.0
    assert_same_motion(m, m2)
    # read -> write -> read is exact to the printed digits
    write_bvh(m2, tmp_path / "again.bvh")
    m3 = read_bvh(tmp_path / "again.bvh")
    assert_same_motion(m2, m3, 1e-5)


def test_write_with_explicit_channels_and_end_sites(tmp_path):
    skel = zeggs()
    skel.end_sites = {skel.index("Head"): np.array([0.0, 12.5, 0.0])}
    m = random_motion(3, frames=5, skel=skel)
    chans = [("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")] + [
        ("Yrotation", "Xrotation", "Zrotation")
    ] * (skel.n_joints - 1)
    write_bvh(m, tmp_path / "x.bvh", channels=chans)
    m2 = read_bvh(tmp_path / "x.bvh")
    assert m2.skeleton.channels == chans
    np.testing.assert_allclose(m2.skeleton.end_sites[skel.index("Head")], [0, 12.5, 0])
    assert_same_motion(m, m2)
    with pytest.raises(ValueError, match="rotation channels"):
        write_bvh(m, tmp_path / "bad.bvh", channels=[("Xrotation", "Yrotation")] * skel.n_joints)


def test_written_file_rows_and_header(tmp_path):
    m = random_motion(4, frames=7)
    write_bvh(m, tmp_path / "h.bvh")
    lines = (tmp_path / "h.bvh").read_text().splitlines()
    i = lines.index("MOTION")
    assert lines[i + 1] == "Frames: 7"
    assert lines[i + 2].startswith("Frame Time: 0.0166666")
    assert len(lines) == i + 3 + 7
    assert all(len(row.split()) == 6 + 3 * 74 for row in lines[i + 3 :])


# --- errors --------------------------------------------------------------------------------------


def expect_error(text_or_bytes, tmp_path, reason: str, line: int | None = "any"):
    p = tmp_path / "bad.bvh"
    if isinstance(text_or_bytes, bytes):
        p.write_bytes(text_or_bytes)
    else:
        p.write_text(text_or_bytes)
    with pytest.raises(BVHError) as info:
        read_bvh(p)
    err = info.value
    assert isinstance(err, InputFileError)
    assert err.path == str(p) and str(p) in str(err)
    assert reason in err.reason, err.reason
    if line != "any":
        assert err.line == line, (err.line, str(err))
    return err


def test_error_empty(tmp_path):
    expect_error("", tmp_path, "empty file", None)
    expect_error("  \n\r\n\t\n", tmp_path, "empty file", None)


def test_error_missing_file(tmp_path):
    with pytest.raises(BVHError, match="not found"):
        read_bvh(tmp_path / "nope.bvh")


def test_error_binary(tmp_path):
    expect_error(b"Kaydara FBX Binary  \x00\x1a\x00\xe8\x1c\x00\x00", tmp_path, "binary file", None)
    with pytest.raises(BVHError, match="binary"):
        parse_bvh_text("HIERARCHY\x00\x00")


def test_error_not_bvh(tmp_path):
    expect_error("hello world\n", tmp_path, "expected 'HIERARCHY'", 1)


def test_error_truncated_hierarchy(tmp_path):
    cut = SMALL[: SMALL.index("JOINT Leg")]
    err = expect_error(cut, tmp_path, "truncated hierarchy")
    assert "'Hips'" in err.reason and "line 3" in err.reason
    expect_error("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 1", tmp_path, "truncated hierarchy", 4)


def test_error_missing_motion(tmp_path):
    expect_error(SMALL[: SMALL.index("MOTION")], tmp_path, "missing MOTION", None)


def test_error_unbalanced_braces(tmp_path):
    extra = SMALL.replace("MOTION", "}\nMOTION")
    expect_error(extra, tmp_path, "unbalanced braces", 21)
    missing = SMALL.replace(
        "    CHANNELS 3 Xrotation Yrotation Zrotation\n  }", "    CHANNELS 3 Xrotation Yrotation Zrotation"
    )
    err = expect_error(missing, tmp_path, "unbalanced braces")
    assert "'Hips'" in err.reason


def test_error_row_wrong_length(tmp_path):
    short = SMALL.replace("0 91 0 0 0 0 0 0 0 10 20 30", "0 91 0 0 0 0 0 0 0 10 20")
    err = expect_error(short, tmp_path, "frame row has 11 values", 25)
    assert "need 12" in err.reason
    long = SMALL.replace("1 90 3 0 0 0 90 0 0 0 0 0", "1 90 3 0 0 0 90 0 0 0 0 0 7")
    expect_error(long, tmp_path, "has 13 values", 24)


def test_error_non_numeric(tmp_path):
    expect_error(
        SMALL.replace("0 91 0 0 0 0 0 0 0 10 20 30", "0 91 0 0 abc 0 0 0 0 10 20 30"),
        tmp_path,
        "non-numeric value 'abc'",
        25,
    )
    expect_error(
        SMALL.replace("0 91 0 0 0 0 0 0 0 10 20 30", "0 91 0 0 1,5 0 0 0 0 10 20 30"), tmp_path, "non-numeric", 25
    )


@pytest.mark.parametrize("bad", ["nan", "NaN", "inf", "-inf"])
def test_error_nan(tmp_path, bad):
    expect_error(SMALL.replace("1 90 3 0 0 0 90", f"1 90 3 {bad} 0 0 90"), tmp_path, "non-finite value", 24)


def test_error_nan_after_blank_line_reports_right_line(tmp_path):
    text = SMALL.replace("1 90 3 0 0 0 90 0 0 0 0 0\n", "1 90 3 0 0 0 90 0 0 0 0 0\n\n").replace(
        "0 91 0 0 0 0", "0 91 0 nan 0 0"
    )
    expect_error(text, tmp_path, "non-finite", 26)


def test_error_offset_not_numeric(tmp_path):
    expect_error(SMALL.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), tmp_path, "expected a number", 8)


def test_error_frames_count_disagrees(tmp_path):
    err = expect_error(
        SMALL.replace("Frames: 2", "Frames: 3"), tmp_path, "'Frames: 3' but the file has 2 frame rows", 22
    )
    assert err.line == 22
    expect_error(SMALL.replace("Frames: 2", "Frames: 1"), tmp_path, "has 2 frame rows", 22)
    expect_error(SMALL.replace("Frames: 2", "Frames: two"), tmp_path, "whole number", 22)


def test_error_zero_frames(tmp_path):
    text = SMALL.replace("Frames: 2", "Frames: 0")
    expect_error(text[: text.index("Frame Time")] + "Frame Time: 0.0166667\n", tmp_path, "zero frames", 22)


def test_error_missing_frame_time(tmp_path):
    expect_error(SMALL.replace("Frame Time: 0.0166667\n", ""), tmp_path, "missing 'Frame Time:'", 23)
    expect_error(SMALL.replace("Frame Time: 0.0166667", "Frame Time:"), tmp_path, "not a number", 23)
    expect_error(SMALL.replace("Frame Time: 0.0166667", "Frame Time: 0"), tmp_path, "must be positive", 23)
    expect_error(SMALL[: SMALL.index("Frames")], tmp_path, "missing 'Frames:'", 21)


def test_error_unknown_channel_and_duplicate_joint(tmp_path):
    expect_error(
        SMALL.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"),
        tmp_path,
        "unknown channel 'Wrotation'",
        18,
    )
    expect_error(SMALL.replace("JOINT Leg", "JOINT Spine"), tmp_path, "duplicate joint name", 15)


def test_parse_text_default_path_in_message():
    with pytest.raises(BVHError, match="<memory>"):
        parse_bvh_text("")


@pytest.mark.slow
def test_large_file_round_trips(tmp_path):
    """36,000 frames of the 75-joint rig (10 minutes at 60 fps) read back whole; its 2 s speed target is measured
    in bench/bvh_parse.py, not here (a timed assertion fails on a slow day of a shared machine)."""
    rng = np.random.default_rng(0)
    skel = zeggs()
    rot = R.euler_to_quat(rng.uniform(-90, 90, size=(36000, skel.n_joints, 3)), degrees=True)
    m = Motion.from_root(skel, 60.0, rng.normal(scale=30, size=(36000, 3)), rot)
    write_bvh(m, tmp_path / "big.bvh")
    m2 = read_bvh(tmp_path / "big.bvh")
    assert m2.n_frames == 36000 and m2.skeleton.names == skel.names
    np.testing.assert_allclose(m2.positions[:, 0], m.positions[:, 0], atol=1e-3)
    same = np.abs(np.sum(m2.rotations * m.rotations, axis=-1))  # |<q, q'>| = 1 for the same rotation
    assert same.min() > 1 - 1e-6


# --- unusable values and files (found by fuzzing) ------------------------------------------------


@pytest.mark.parametrize(
    "old, new, reason, line",
    [
        ("Frame Time: 0.0166667", "Frame Time: 1e-320", "expected 1 to 1000 fps", 23),
        ("Frame Time: 0.0166667", "Frame Time: 10", "is 0.1 fps", 23),
        ("Frame Time: 0.0166667", "Frame Time: 1e300", "expected 1 to 1000 fps", 23),
        ("Frame Time: 0.0166667", "Frame Time: 0.0002", "is 5e+03 fps", 23),
        ("Frame Time: 0.0166667", "Frame Time: 1_0", "not a number", 23),
        ("Frames: 2", "Frames: \u00b2", "whole number", 22),
        ("Frames: 2", "Frames: \u0662", "whole number", 22),
        ("Frames: 2", "Frames: " + "9" * 5000, "whole number", 22),
        ("Frames: 2", "Frames: -2", "whole number", 22),
        ("CHANNELS 3 Zrotation", "CHANNELS \u2462 Zrotation", "CHANNELS count must be 0-6", 9),
        ("CHANNELS 3 Zrotation", "CHANNELS " + "9" * 5000 + " Zrotation", "CHANNELS count must be 0-6", 9),
        ("CHANNELS 3 Zrotation", "CHANNELS -3 Zrotation", "CHANNELS count must be 0-6", 9),
        ("OFFSET 0 10 0", "OFFSET 0 1e300 0", "OFFSET y is out of range", 8),
        ("OFFSET 0 10 0", "OFFSET 0 1_0 0", "expected a number for OFFSET y, got '1_0'", 8),
        ("OFFSET 0 10 0", "OFFSET 0 \u0661 0", "expected a number", 8),
        ("OFFSET 0 10 0", "OFFSET 0 inf 0", "OFFSET y is non-finite", 8),
        ("1 90 3 0 0 0 90", "1 1e308 3 0 0 0 90", "value 1e308 in frame data is out of range", 24),
        ("1 90 3 0 0 0 90", "1 90 3 0 -2e6 0 90", "out of range", 24),
        ("1 90 3 0 0 0 90", "1 9_0 3 0 0 0 90", "non-numeric value '9_0'", 24),
        ("1 90 3 0 0 0 90", "1 90 \u0663 0 0 0 90", "non-numeric value", 24),
    ],
)
def test_error_unusable_values(tmp_path, old, new, reason, line):
    assert old in SMALL
    expect_error(SMALL.replace(old, new), tmp_path, reason, line)


def test_values_at_the_bounds_are_read():
    m = parse_bvh_text(SMALL.replace("1 90 3 0 0 0 90", "1e6 -1e6 1e-320 0 999999.5 0 90"))
    assert m.positions[0, 0].tolist() == [1e6, -1e6, 1e-320]
    assert parse_bvh_text(SMALL.replace("Frame Time: 0.0166667", "Frame Time: 1")).fps == 1.0
    assert parse_bvh_text(SMALL.replace("Frame Time: 0.0166667", "Frame Time: 0.001")).fps == 1000.0


@pytest.mark.timeout(30)
def test_error_not_a_regular_file(tmp_path):
    import os

    fifo = tmp_path / "pipe.bvh"
    os.mkfifo(fifo)  # opening it would wait for a writer forever
    for path in (fifo, "/dev/zero"):  # /dev/zero would be read until memory runs out
        with pytest.raises(BVHError, match="not a regular file") as info:
            read_bvh(path)
        assert info.value.path == str(path)
    with pytest.raises(BVHError, match="is a directory"):
        read_bvh(tmp_path)


def test_error_file_too_large(tmp_path, monkeypatch):
    import gesture_core.bvh as bvh

    monkeypatch.setattr(bvh, "MAX_FILE_BYTES", len(SMALL) - 1)
    expect_error(SMALL, tmp_path, "MB is read", None)


_FUZZ_TOKENS = ["1e-320", "1e308", "-1e308", "1e300", "nan", "-inf", "\u00b2", "\u2462", "\u0663", "1_0", "9" * 5000,
                "99999999999999", "-1", "-7", "0", "10", "0x1p3", "{", "}", "ROOT", "JOINT", "End", "Site", "MOTION",
                "Frames:", "CHANNELS", "OFFSET", "\x00", "\r", "\x0c", "\u2028", "\xa0",
                "1e-320", "1e6", "-999999.5", "+5", "5.", ".5", "-0", "1E3", "0.001", "1"]  # usable numbers too


def _mutate(text: str, rng) -> str:
    """One to three random edits: flip, insert or delete bytes; swap a token or a header value; truncate."""
    for _ in range(int(rng.choice([1, 1, 2, 3]))):
        i = int(rng.integers(0, len(text) + 1))
        op = rng.choice(["flip", "insert", "delete", "token", "header", "truncate"], p=[0.15, 0.1, 0.1, 0.45, 0.15, 0.05])
        if op == "flip":
            text = text[:i] + chr(int(rng.integers(0, 256))) + text[i + 1 :]
        elif op == "insert":
            text = text[:i] + "".join(map(chr, rng.integers(0, 256, int(rng.integers(1, 8))))) + text[i:]
        elif op == "delete":
            text = text[:i] + text[i + int(rng.integers(1, 200)) :]
        elif op == "truncate":
            text = text[:i]
        else:
            pattern = r"\S+" if op == "token" else rng.choice([r"Frames:\s*(\S+)", r"Frame Time:\s*(\S+)"])
            spans = [m.span(m.lastindex or 0) for m in re.finditer(pattern, text)]
            if spans:
                a, b = spans[int(rng.integers(len(spans)))]
                text = text[:a] + str(rng.choice(_FUZZ_TOKENS)) + text[b:]
    return text


def test_fuzzed_files_give_bvh_error_or_a_motion(tmp_path):
    """Seeded mutations of a real style take: every parse succeeds or raises BVHError, each within 10 s."""
    import time
    from pathlib import Path

    full = (Path(__file__).resolve().parents[1] / "examples" / "style_happy.bvh").read_text()
    head, body = full.split("MOTION\n")
    rows = body.splitlines()[2:]
    short = f"{head}MOTION\nFrames: 12\nFrame Time: 0.0166666667\n" + "\n".join(rows[:12]) + "\n"
    rng = np.random.default_rng(1234)
    path, outcomes = tmp_path / "fuzz.bvh", {"ok": 0, "error": 0}
    for case in range(300):
        text = _mutate(full if case % 10 == 0 else short, rng)
        path.write_bytes(text.encode("utf-8", "surrogatepass") if rng.random() < 0.5 else text.encode("latin-1", "replace"))
        t0 = time.perf_counter()
        try:
            m = read_bvh(path)
            assert np.isfinite(m.positions).all() and np.isfinite(m.rotations).all() and 1 <= m.fps <= 1000
            outcomes["ok"] += 1
        except BVHError as e:
            assert e.path == str(path)
            outcomes["error"] += 1
        except Exception as e:  # pragma: no cover - the failure report
            pytest.fail(f"case {case}: {type(e).__name__}: {e}")
        assert time.perf_counter() - t0 < 10, f"case {case} took {time.perf_counter() - t0:.1f} s"
    assert min(outcomes.values()) >= 20, outcomes  # both outcomes were exercised


def test_slow_style_example_is_cut_to_its_first_minute_before_resampling(tmp_path):
    """A 1 fps take of 90 s would be 5,341 frames at 60 fps; only its first 60 s are resampled, with a warning."""
    from gesture_core.generate import MAX_STYLE_SECONDS, StyleTrimmed, load_style_motion

    m = random_motion(3, frames=90)
    write_bvh(Motion(m.skeleton, 1.0, m.positions, m.rotations), tmp_path / "slow.bvh")
    with pytest.warns(StyleTrimmed, match="90.0 s long; only its first 60 s are used"):
        style = load_style_motion(tmp_path / "slow.bvh")
    assert style.fps == 60 and style.n_frames == (MAX_STYLE_SECONDS - 1) * 60 + 1
