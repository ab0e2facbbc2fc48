"""BOP19 results CSV: exact lines (R row-wise, t in mm, per-image time) and round trips."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from yolopose.detections import ImageDetections
from yolopose.evaluate.bop_results import BOP19_HEADER, BopResultsError, read_bop_results_csv, write_bop_results_csv


def make_dets(scene_id, im_id, obj_ids, Rs, ts, scores, time_s) -> ImageDetections:
    n = len(obj_ids)
    return ImageDetections(
        scene_id,
        im_id,
        np.asarray(obj_ids, np.int32),
        np.asarray(scores, np.float32),
        np.ones((n, 4), np.float32),
        np.asarray(Rs, np.float32).reshape(n, 3, 3),
        np.asarray(ts, np.float32).reshape(n, 3),
        np.ones((n, 32, 2), np.float32),
        time_s,
    )


# A rotation that is not symmetric, so row-wise and column-wise order differ: R[0, 1] = -1, R[1, 0] = 1.
RZ90 = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]


def test_exact_lines(tmp_path):
    path = tmp_path / "yolopose_ycbv-test.csv"
    write_bop_results_csv(
        path,
        [
            make_dets(48, 1, [1, 13], [RZ90, np.eye(3)], [[0.1, -0.02, 0.75], [0, 0.0125, 1.2]], [0.9, 0.25], 0.017),
            make_dets(48, 2, [], np.zeros((0, 3, 3)), np.zeros((0, 3)), [], 0.02),  # no rows for an empty image
            make_dets(49, 7, [5], [np.eye(3)], [[0, 0, 0.5]], [1.0], -1.0),
        ],
    )
    assert path.read_text().splitlines() == [
        "scene_id,im_id,obj_id,score,R,t,time",
        "48,1,1,0.9,0 -1 0 1 0 0 0 0 1,100 -20 750,0.017",
        "48,1,13,0.25,1 0 0 0 1 0 0 0 1,0 12.5 1200,0.017",
        "49,7,5,1,1 0 0 0 1 0 0 0 1,0 0 500,-1",
    ]
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # the temp file was renamed, not left behind


def test_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    Rs = Rotation.random(5, random_state=4).as_matrix()
    ts = rng.uniform(-0.3, 0.3, (5, 3)) + [0, 0, 1.0]
    original = [
        make_dets(50, 3, [1, 2, 2], Rs[:3], ts[:3], [0.8, 0.6, 0.31], 0.0213),
        make_dets(51, 0, [21, 4], Rs[3:], ts[3:], [0.99, 0.5], float("nan")),
    ]
    path = tmp_path / "results.csv"
    write_bop_results_csv(path, original)
    back = read_bop_results_csv(path)
    assert [(d.scene_id, d.im_id) for d in back] == [(50, 3), (51, 0)]
    for a, b in zip(original, back, strict=True):
        np.testing.assert_array_equal(a.obj_id, b.obj_id)
        np.testing.assert_array_equal(a.score, b.score)  # float32 written in its shortest exact form
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_allclose(a.t, b.t, rtol=2e-7)  # one float32 rounding in mm
        assert b.bbox.shape == (len(a), 4) and b.keypoints_2d.shape == (len(a), 0, 2)
    assert back[0].time_s == pytest.approx(0.0213)
    assert back[1].time_s == -1.0  # NaN time is unknown


def test_rejects_bad_files(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t\n")
    with pytest.raises(BopResultsError, match="header"):
        read_bop_results_csv(path)
    path.write_text(
        f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n1,1,2,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.2\n"
    )
    with pytest.raises(BopResultsError, match="bad.csv:3: time"):
        read_bop_results_csv(path)
    path.write_text(f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0,0 0 500,0.1\n")
    with pytest.raises(BopResultsError, match="R must have 9 values"):
        read_bop_results_csv(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"scene_id,im_id\n", "the first line must be the BOP19 header"),
        (f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500\n".encode(), ":2: expected 7 comma-separated fields"),
        (f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n".encode("utf-16"), "not UTF-8 text (byte 0xff"),
        (f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 5\xe9,0.1\n".encode("latin-1"), "not UTF-8 text (byte 0xe9"),
    ],
    ids=["header", "fields", "utf-16", "latin-1"],
)
def test_every_error_names_the_file(tmp_path, content, message):
    path = tmp_path / "results.csv"
    path.write_bytes(content)
    with pytest.raises(BopResultsError) as info:
        read_bop_results_csv(path)
    assert str(info.value).startswith(str(path)) and message in str(info.value), info.value


def test_times_within_a_millisecond_are_one_image_time(tmp_path):
    """bop_toolkit accepts per-image times that differ by under 1 ms (its writers round them)."""
    path = tmp_path / "near.csv"
    path.write_text(
        f"{BOP19_HEADER}\n1,1,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1\n1,1,2,0.5,1 0 0 0 1 0 0 0 1,0 0 500,0.1009\n"
    )
    (image,) = read_bop_results_csv(path)
    assert image.time_s == pytest.approx(0.1) and len(image) == 2


GOOD_R, GOOD_T = "1 0 0 0 1 0 0 0 1", "0 0 500"


@pytest.mark.parametrize(
    ("score", "R", "t", "time", "message"),
    [
        ("0.5", "nan 0 0 0 1 0 0 0 1", GOOD_T, "0.1", "R must be finite"),
        ("0.5", GOOD_R, "0 nan 500", "0.1", "t must be finite"),
        ("0.5", GOOD_R, "0 0 inf", "0.1", "t must be finite"),
        ("0.5", "2 0 0 0 2 0 0 0 2", GOOD_T, "0.1", r"R is not a rotation \(orthonormal with det \+1 within 0\.001\)"),
        ("0.5", "-1 0 0 0 -1 0 0 0 -1", GOOD_T, "0.1", "R is not a rotation"),  # orthonormal, det -1
        ("0.5", GOOD_R, GOOD_T, "-5", r"time must be seconds >= 0 or -1 \(unknown\), got '-5'"),
        ("0.5", GOOD_R, GOOD_T, "nan", "time must be seconds >= 0 or -1"),
        ("nan", GOOD_R, GOOD_T, "0.1", "score must be a finite number, got 'nan'"),
    ],
)
def test_rows_that_cannot_be_scored_are_refused_with_their_line(tmp_path, score, R, t, time, message):  # noqa: N803
    path = tmp_path / "bad.csv"
    path.write_text(f"{BOP19_HEADER}\n1,1,1,0.5,{GOOD_R},{GOOD_T},0.1\n1,1,2,{score},{R},{t},{time}\n")
    with pytest.raises(BopResultsError, match=rf"bad\.csv:3: {message}"):
        read_bop_results_csv(path)


def test_unknown_time_and_a_rounded_rotation_are_accepted(tmp_path):
    """BOP's -1 (time unknown) is kept; an R written with 4 decimals is a rotation within the tolerance."""
    R = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()  # noqa: N806
    path = tmp_path / "ok.csv"
    path.write_text(f"{BOP19_HEADER}\n1,1,1,0.5,{' '.join(f'{v:.4f}' for v in R.reshape(9))},{GOOD_T},-1\n")
    (image,) = read_bop_results_csv(path)
    assert image.time_s == -1.0
    np.testing.assert_allclose(image.R[0], R, atol=1e-4)
