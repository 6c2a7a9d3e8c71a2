"""Masks and keypoints that ``studio template`` makes itself when none are given: keyed and
detected by the suite's own stages, compared here with the simulator's truth."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from capture.keypoints.mediapipe_detector import mediapipe_available
from capture.template.character import read_keypoints, triangulate_landmarks
from capture.template.inputs import inputs_dir, prepare_inputs
from rig.errors import ConfigError
from rig.formats.studio import read_calibration

MIN_KEYED_IOU = 0.97
"""Keyed mask vs the true mask, per camera: measured 0.987-0.993 on the 8-camera, 512 px set
(the soft edge and the shadow on the floor)."""
MAX_LANDMARK_MEDIAN_MM = 45.0
"""Triangulated MediaPipe landmarks vs the simulator's: measured 32 mm median. BlazePose's points
are not the simulator's landmarks (ears, eyes, toes on the surface; hips higher), so this checks
that every landmark was found in enough views, not the detector's accuracy."""

needs_mediapipe = pytest.mark.skipif(not mediapipe_available(),
                                     reason="mediapipe is not installed (extra: keypoints)")


@pytest.fixture(scope="module")
def made(tpose_small, tmp_path_factory):
    """``(inputs, calibration path, subject path)``: nothing given, everything made."""
    root = tmp_path_factory.mktemp("made")
    cal = root / "calibration.yaml"
    shutil.copyfile(tpose_small / "ground_truth" / "calibration.yaml", cal)
    lines: list[str] = []
    inputs = prepare_inputs(tpose_small, cal, root / "S", log=lines.append)
    return inputs, cal, root / "S", lines


@needs_mediapipe
def test_masks_are_keyed_beside_the_subject(made, tpose_small):
    inputs, _, subject, lines = made
    assert inputs.masks_dir == inputs_dir(subject) / "masks" == subject.parent / "S_inputs" / "masks"
    assert inputs.masks_source.startswith("keyed") and any("--masks" in m for m in lines)
    for cam in read_calibration(tpose_small / "ground_truth" / "calibration.yaml").names:
        keyed = cv2.imread(str(inputs.masks_dir / cam / "000000.png"), cv2.IMREAD_GRAYSCALE) > 127
        true = cv2.imread(str(tpose_small / "ground_truth" / "masks" / cam / "000000.png"),
                          cv2.IMREAD_GRAYSCALE) > 127
        assert (keyed & true).sum() / (keyed | true).sum() > MIN_KEYED_IOU, cam


@needs_mediapipe
def test_keypoints_are_detected(made, tpose_small):
    inputs, cal, subject, lines = made
    assert inputs.keypoints == inputs_dir(subject) / "keypoints.npz"
    assert inputs.keypoints_source.startswith("detected") and any("--keypoints" in m
                                                                   for m in lines)
    X = triangulate_landmarks(read_calibration(cal), read_keypoints(inputs.keypoints))
    truth = np.load(tpose_small / "ground_truth" / "motion.npz")["landmarks"][0]
    assert np.median(1000 * np.linalg.norm(X - truth, axis=1)) < MAX_LANDMARK_MEDIAN_MM


@needs_mediapipe
def test_made_inputs_are_not_replaced_without_force(made, tpose_small):
    _, cal, subject, _ = made
    with pytest.raises(ConfigError, match="S_inputs already exists.*--force"):
        prepare_inputs(tpose_small, cal, subject)


def test_given_inputs_are_used_as_they_are(tpose_small, tmp_path):
    gt = tpose_small / "ground_truth"
    inputs = prepare_inputs(tpose_small, gt / "calibration.yaml", tmp_path / "S",
                            masks_dir=gt / "masks", keypoints=gt / "landmarks2d.npz")
    assert (inputs.masks_source, inputs.keypoints_source) == ("given", "given")
    assert not inputs_dir(tmp_path / "S").exists()


@needs_mediapipe
def test_a_recorded_tpose_is_written_out_as_photos(made, tpose_small, tmp_path):
    """The T-pose recorded by the studio (a recorder session of RGB cameras, its plates in
    ``SESSION/background/``): its frame is written out as a photo set beside the subject,
    with the plates, and keyed and detected from there, as ``studio template`` does; the
    masks and keypoints are those of the photo set itself (the same pixels). A frame not
    every camera recorded is refused, naming the cameras."""
    from rig.formats.session import SessionWriter

    made_inputs, cal, _, _ = made
    cams = read_calibration(cal).names
    session = tmp_path / "session"
    with SessionWriter(session, list(cams), host="h") as w:
        for cam in cams:
            rgb = cv2.imread(str(tpose_small / cam / "000000.png"))[..., ::-1]
            for ti in (7, 8):
                if ti == 8 and cam == cams[0]:
                    continue  # the first camera missed trigger 8
                w.write(cam, ti, np.ascontiguousarray(rgb), device_frame_id=ti,
                        device_timestamp_ns=ti, host_ns=ti)
    shutil.copytree(tpose_small / "background", session / "background")
    lines: list[str] = []
    inputs = prepare_inputs(session, cal, tmp_path / "S", log=lines.append)
    assert inputs.frame == 7 and inputs.photos_dir == inputs_dir(tmp_path / "S") / "photos"
    assert any("is a recording" in m for m in lines)
    for cam in cams:
        photo = cv2.imread(str(inputs.photos_dir / cam / "000007.png"))
        assert np.array_equal(photo, cv2.imread(str(tpose_small / cam / "000000.png")))
        plates = sorted((inputs.photos_dir / "background" / cam).glob("*.png"))
        assert len(plates) == len(list((tpose_small / "background" / cam).glob("*.png")))
        mask = cv2.imread(str(inputs.masks_dir / cam / "000007.png"), cv2.IMREAD_GRAYSCALE)
        want = cv2.imread(str(made_inputs.masks_dir / cam / "000000.png"), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(mask, want), cam
    np.testing.assert_allclose(read_keypoints(inputs.keypoints, frame=7).uv,
                               read_keypoints(made_inputs.keypoints).uv, atol=1e-3)
    with pytest.raises(Exception, match=f"--frame 8: not recorded by camera {cams[0]}"):
        prepare_inputs(session, cal, tmp_path / "S2", frame=8)


def test_a_recorded_tpose_frame_no_camera_has_is_one_line(tpose_small, tmp_path, capsys):
    """``studio template SESSION --frame N`` for a frame the session does not hold: one line
    naming the frame, exit code 2, nothing written."""
    from rig.cli.main import main
    from rig.formats.session import SessionWriter
    from tests.one_line import one_line_error

    gt = tpose_small / "ground_truth"
    cams = read_calibration(gt / "calibration.yaml").names
    session = tmp_path / "session"
    with SessionWriter(session, list(cams), host="h") as w:
        for cam in cams:
            rgb = cv2.imread(str(tpose_small / cam / "000000.png"))[..., ::-1]
            w.write(cam, 3, np.ascontiguousarray(rgb), device_frame_id=3,
                    device_timestamp_ns=3, host_ns=3)
    code = main(["template", str(session), "--calibration", str(gt / "calibration.yaml"),
                 "-o", str(tmp_path / "S"), "--frame", "99", "--masks", str(gt / "masks"),
                 "--keypoints", str(gt / "landmarks2d.npz")])
    one_line_error(capsys, code, "--frame 99", str(session))
    assert not (tmp_path / "S").exists() and not (tmp_path / "S_inputs").exists()
