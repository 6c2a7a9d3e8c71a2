"""OpenPose JSON import (hand-written BODY_25 / BODY_25B files), the mapping tables checked by
name against the published keypoint orders, and the BODY_25 write/read round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.keypoints.mediapipe_detector import BLAZEPOSE_TO_STUDIO
from capture.keypoints.openpose_json import (
    BODY25_TO_STUDIO,
    BODY25B_TO_STUDIO,
    frame_number,
    read_openpose_file,
    read_openpose_folder,
    write_openpose_folder,
)
from rig.errors import ConfigError, FileFormatError
from rig.formats.keypoints import LANDMARK_NAMES, Keypoints

# the published keypoint orders, written out here independently of the code under test
BODY_25 = ["Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
           "MidHip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye",
           "REar", "LEar", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel"]
BODY_25B = ["Nose", "LEye", "REye", "LEar", "REar", "LShoulder", "RShoulder", "LElbow",
            "RElbow", "LWrist", "RWrist", "LHip", "RHip", "LKnee", "RKnee", "LAnkle", "RAnkle",
            "UpperNeck", "HeadTop", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe",
            "RHeel"]
BLAZEPOSE = ["nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner",
             "right_eye", "right_eye_outer", "left_ear", "right_ear", "mouth_left",
             "mouth_right", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
             "left_wrist", "right_wrist", "left_pinky", "right_pinky", "left_index",
             "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip", "left_knee",
             "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
             "left_foot_index", "right_foot_index"]


def _studio_to_blazepose_name(name: str) -> str:
    side = {"R": "right_", "L": "left_"}
    part = {"Shoulder": "shoulder", "Elbow": "elbow", "Wrist": "wrist", "Hip": "hip",
            "Knee": "knee", "Ankle": "ankle", "Eye": "eye", "Ear": "ear",
            "BigToe": "foot_index"}
    return side[name[0]] + part[name[1:]]


def test_body25_table_is_the_identity_on_names() -> None:
    for m, src in enumerate(BODY25_TO_STUDIO):
        assert [BODY_25[i] for i in src] == [LANDMARK_NAMES[m]]


def test_body25b_table_by_name_and_neck_unused() -> None:
    mids = {"Neck": {"LShoulder", "RShoulder"}, "MidHip": {"LHip", "RHip"}}
    for m, src in enumerate(BODY25B_TO_STUDIO):
        name = LANDMARK_NAMES[m]
        got = {BODY_25B[i] for i in src}
        assert got == mids.get(name, {name}), name
    assert not any(17 in src for src in BODY25B_TO_STUDIO)  # UpperNeck sits under the chin


def test_blazepose_table_by_name() -> None:
    mids = {"Neck": {"left_shoulder", "right_shoulder"}, "MidHip": {"left_hip", "right_hip"}}
    for m, src in enumerate(BLAZEPOSE_TO_STUDIO):
        name = LANDMARK_NAMES[m]
        got = {BLAZEPOSE[i] for i in src}
        want = mids.get(name) or ({"nose"} if name == "Nose" else
                                  {_studio_to_blazepose_name(name)})
        assert got == want, name


def _people(*rows: np.ndarray) -> dict:
    return {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": r.ravel().tolist()}
                                       for r in rows]}


def _body(offset: float = 0.0, conf: float = 0.9) -> np.ndarray:
    """25 points x = 10 i + offset, y = 100 + i, confidence conf."""
    i = np.arange(25, dtype=np.float64)
    return np.stack([10 * i + offset, 100 + i, np.full(25, conf)], axis=1)


def test_read_body25_file(tmp_path) -> None:
    body = _body()
    body[4] = 0.0  # RWrist not detected: OpenPose writes 0, 0, 0
    p = tmp_path / "000012_keypoints.json"
    p.write_text(json.dumps(_people(body)))
    uv, conf = read_openpose_file(p, "BODY_25")
    np.testing.assert_array_equal(uv[0], [0, 100])
    np.testing.assert_array_equal(uv[19], [190, 119])  # LBigToe <- 19
    np.testing.assert_array_equal(uv[20], [220, 122])  # RBigToe <- 22
    assert np.isnan(uv[4]).all() and conf[4] == 0
    assert conf[0] == pytest.approx(0.9)


def test_read_body25b_file(tmp_path) -> None:
    body = _body()
    body[17] = (5000.0, 5000.0, 1.0)  # UpperNeck: must not appear anywhere
    p = tmp_path / "f_000000000003_keypoints.json"
    p.write_text(json.dumps(_people(body)))
    uv, conf = read_openpose_file(p, "BODY_25B")
    np.testing.assert_array_equal(uv[1], (body[5, :2] + body[6, :2]) / 2)  # Neck
    np.testing.assert_array_equal(uv[8], (body[11, :2] + body[12, :2]) / 2)  # MidHip
    np.testing.assert_array_equal(uv[2], body[6, :2])   # RShoulder <- 6
    np.testing.assert_array_equal(uv[15], body[2, :2])  # REye <- 2
    assert not (uv == 5000.0).any()


def test_most_confident_person_wins(tmp_path) -> None:
    p = tmp_path / "000001_keypoints.json"
    p.write_text(json.dumps(_people(_body(0.0, 0.3), _body(7.0, 0.8))))
    uv, conf = read_openpose_file(p)
    assert uv[0, 0] == 7.0 and conf[0] == pytest.approx(0.8)
    p.write_text(json.dumps({"version": 1.3, "people": []}))
    uv, conf = read_openpose_file(p)
    assert np.isnan(uv).all() and (conf == 0).all()


def test_malformed_files_name_the_file(tmp_path) -> None:
    p = tmp_path / "000001_keypoints.json"
    p.write_text("{not json")
    with pytest.raises(FileFormatError, match="000001_keypoints.json"):
        read_openpose_file(p)
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": [1, 2, 3]}]}))
    with pytest.raises(FileFormatError, match="75 numbers"):
        read_openpose_file(p)
    with pytest.raises(ConfigError, match="BODY_25"):
        read_openpose_file(p, "COCO")
    with pytest.raises(FileFormatError, match="frame number"):
        frame_number(tmp_path / "keypoints.json")


def test_folder_layouts_and_camera_order(tmp_path) -> None:
    for cam, sub in (("cam2", "cam2_json"), ("cam10", "cam10")):
        d = tmp_path / sub
        d.mkdir()
        for f in (3, 5):
            (d / f"{cam}_{f:012d}_keypoints.json").write_text(json.dumps(_people(_body(f))))
    kp = read_openpose_folder(tmp_path, model="BODY_25")
    assert kp.cameras == ["cam2", "cam10"]  # natural order, not string order
    np.testing.assert_array_equal(kp.frames, [3, 5])
    assert kp.uv[1, 0, 0, 0] == 5.0
    kp2 = read_openpose_folder(tmp_path, cameras=["cam10", "cam2"], frames=[3, 4, 5])
    assert kp2.cameras == ["cam10", "cam2"]
    assert np.isnan(kp2.uv[1]).all()  # frame 4 has no file
    with pytest.raises(FileFormatError, match="cam99"):
        read_openpose_folder(tmp_path, cameras=["cam99"])


def test_body25_write_read_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1000, (4, 3, 21, 2))
    conf = rng.uniform(0.1, 1.0, (4, 3, 21))
    conf[1, 2] = 0.0  # a view with nobody
    kp = Keypoints(["a", "b", "c"], [0, 1, 2, 9], uv, conf, "x")
    write_openpose_folder(tmp_path, kp)
    got = read_openpose_folder(tmp_path, cameras=kp.cameras)
    np.testing.assert_array_equal(got.frames, kp.frames)
    np.testing.assert_array_equal(got.uv, kp.uv)  # JSON floats are exact
    np.testing.assert_array_equal(got.confidence, kp.confidence)
