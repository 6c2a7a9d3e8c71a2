"""Keying fixtures: small simulated sessions (tests/capture/keying/simsession.py) and helpers."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.cli.main import main
from tests.capture.keying.simsession import BLUR, SMALL, render

#: the cameras of ``small_session``
CAMERAS = ("cam00", "cam01", "cam02")


@pytest.fixture(scope="session")
def small_session(tmp_path_factory) -> Path:
    """3 cameras x 6 frames at 384 px, image folders with raw Bayer frames and plates."""
    return render(tmp_path_factory, "small", SMALL)


@pytest.fixture(scope="session")
def blur_session(tmp_path_factory) -> Path:
    """2 cameras x 4 frames at 384 px with motion blur."""
    return render(tmp_path_factory, "blur", BLUR)


@pytest.fixture(scope="session")
def capture(small_session, tmp_path_factory) -> Path:
    """An image-folder take: ``small_session``'s frames and plates, without its truth."""
    import shutil

    root = tmp_path_factory.mktemp("capture") / "take"
    for cam in CAMERAS:
        shutil.copytree(small_session / cam, root / cam)
        shutil.copytree(small_session / "background" / cam, root / "background" / cam)
    return root


@pytest.fixture(scope="session")
def keyed(capture, tmp_path_factory) -> Path:
    """``capture`` keyed by ``studio key --soft --dt`` (plates)."""
    out = tmp_path_factory.mktemp("keyed") / "out"
    assert main(["key", str(capture), "-o", str(out), "--workers", "2", "--soft", "--dt"]) == 0
    return out


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img > 127


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def boundary_error_px(pred: np.ndarray, truth: np.ndarray) -> float:
    """Misclassified pixels per pixel of the true outline: the mean distance, in pixels, by
    which the keyed outline misses the true one (resolution-independent, unlike IoU)."""
    cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    outline = truth & ~cv2.erode(truth.astype(np.uint8), cross).astype(bool)
    return float((pred ^ truth).sum() / max(outline.sum(), 1))
