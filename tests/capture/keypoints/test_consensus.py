"""The association's leave-one-out consensus check (issue 16, the real clip's cam03 from frame
88): a second person who overlaps the subject exactly in one image, where the subject was
missed, is not taken for the subject there. Synthetic, known truth: the stick figure of
``synthetic.py`` seen by 4 cameras at 1024 px, a second person made by scaling it about camera
cam02's centre by 1.15 and moving it 0.15 or 0.2 m sideways in cam02's image (in cam02 it lies
8-11 % of the body's size off the subject, which the gates of the assignment let through; half
a metre away in the other views). A shift of 0.1 m (6 %) is within the check's floor (5 % of
the body: detector definitions) and still passes; 0.3 m takes the track from the first frame
(the search's start), with or without the check."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.association import AssociationConfig, associate_subject
from rig.geometry.projection import project

from .synthetic import synthetic_tracks

F, NOISE_PX, OVERLAP_CAM, MISSED = 60, 2.0, 2, slice(30, 60)


@pytest.fixture(scope="module", params=[0.15, 0.2])
def scene(request):
    shift_m = request.param
    rig, X, uv = synthetic_tracks(F, n_cameras=4)
    cam = rig.cameras[OVERLAP_CAM]
    # 15 % further from cam02 and shift_m sideways in its image: overlaps the subject there
    B = cam.center_world + 1.15 * (X - cam.center_world) + shift_m * cam.R_cam_world[0]
    by = np.stack([project(B.reshape(-1, 3), cam).reshape(F, -1, 2) for cam in rig], axis=1)
    rng = np.random.default_rng(2)
    uv = uv + rng.normal(0, NOISE_PX, uv.shape)
    by = by + rng.normal(0, NOISE_PX, by.shape)
    people_uv, people_conf = [], []
    for f in range(F):
        row_uv, row_conf = [], []
        for c in range(len(rig)):
            # the second person first (the more confident); the subject missed in cam02 late on
            missed = c == OVERLAP_CAM and MISSED.start <= f < MISSED.stop
            cands = [by[f, c]] + ([] if missed else [uv[f, c]])
            row_uv.append(np.stack(cands))
            row_conf.append(np.stack([np.full(uv.shape[2], 0.95)]
                                     + ([] if missed else [np.full(uv.shape[2], 0.7)])))
        people_uv.append(row_uv)
        people_conf.append(row_conf)
    return rig, people_uv, people_conf


def _choose(scene, check: bool) -> np.ndarray:
    rig, people_uv, people_conf = scene
    choice, _ = associate_subject(people_uv, people_conf, rig.cameras, np.arange(F),
                                  AssociationConfig(consensus_check=check), rig.names)
    return choice


def test_the_overlapping_person_is_not_taken(scene) -> None:
    choice = _choose(scene, True)
    # the subject is candidate 1 where it was detected, nobody is right where it was missed
    assert (choice[:MISSED.start] == 1).all()
    assert (np.delete(choice[MISSED], OVERLAP_CAM, axis=1) == 1).all()
    assert (choice[MISSED, OVERLAP_CAM] == -1).all()


def test_without_the_check_the_overlapping_person_is_taken(scene) -> None:
    """The failure the check is for: the gates compare cam02 with a pose it helped make."""
    choice = _choose(scene, False)
    assert (choice[MISSED, OVERLAP_CAM] == 0).all()
