"""The T-pose photo set and its sparse reconstruction with COLMAP (pycolmap).

A T-pose set is one frame per camera: ``TPOSE/<camera>/000000.png`` (or ``TPOSE/<camera>.png``),
the rig in ``calibration.yaml`` and one foreground mask per camera (``MASKS/<camera>/000000.png``
or ``MASKS/<camera>.png``, 0 = background, anything else = subject). :func:`load_photo_set`
reads and checks them; the error messages name the camera and the file.

Sparse points (:func:`sparse_points`): SIFT features inside the masks of the images cut to the
masks' bounding boxes (OpenCV's SIFT written into COLMAP's database in COLMAP's conventions,
:func:`opencv_sift`, or COLMAP's own extraction), matching with geometric verification between
neighbouring cameras (:func:`camera_pairs`), then triangulation with the rig's poses and
intrinsics held fixed (``pycolmap.triangulate_points``); seeded, so the same photos give the
same points. Only when the poses are unknown does :func:`sparse_points` fall back to exhaustive
matching and full incremental SfM, whose model is then aligned to nothing (its scale is
arbitrary). Dense stereo (``patch_match_stereo``) needs CUDA: :func:`dense_available` says
whether this pycolmap has it; nothing here depends on it.

Conventions: pixel centres at integer coordinates inside the suite (COLMAP's half-pixel shift is
handled by :mod:`rig.formats.colmap`, and by :func:`opencv_sift` for keypoints); world frame of
the calibration; metres.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, FileFormatError
from rig.formats.images import read_mask, read_rgb
from rig.rig import Rig

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
MIN_CAMERAS = 4
"""Fewer cameras than this cannot carve a usable hull of a person."""


@dataclass
class PhotoSet:
    """One T-pose frame of C cameras: images, masks and the calibrated rig."""

    rig: Rig
    """The calibrated rig; ``rig.cameras[c]`` took ``images[c]``."""
    images: list[np.ndarray]
    """C RGB images ``(H, W, 3)`` uint8."""
    masks: list[np.ndarray]
    """C foreground masks ``(H, W)`` bool (True = subject)."""
    image_paths: list[Path]
    """The file of each image."""
    mask_paths: list[Path] = field(default_factory=list)
    """The file of each mask (empty when the masks were given as arrays)."""

    @property
    def cameras(self) -> list[Camera]:
        return list(self.rig.cameras)

    @property
    def names(self) -> list[str]:
        return self.rig.names

    def __len__(self) -> int:
        return len(self.images)


def _find_image(folder: Path, camera: str, frame: int) -> Path | None:
    """``folder/<camera>/<frame:06d>.<ext>`` or ``folder/<camera>.<ext>``."""
    for suffix in IMAGE_SUFFIXES:
        for path in (folder / camera / f"{frame:06d}{suffix}", folder / f"{camera}{suffix}"):
            if path.is_file():
                return path
    return None


def load_photo_set(tpose_dir: str | Path, rig: Rig, masks_dir: str | Path, *,
                   frame: int = 0) -> PhotoSet:
    """Read the T-pose images and masks of every rig camera.

    Args:
        tpose_dir: folder with ``<camera>/<frame:06d>.png`` (or ``<camera>.png``).
        rig: the calibrated rig; every camera must have an image and a mask.
        masks_dir: folder with the foreground masks, same layout.
        frame: frame index of the T-pose image.
    Raises:
        FileFormatError: a missing or unreadable image or mask, or one whose size disagrees with
            the calibration (names the camera and the file).
        ConfigError: fewer than :data:`MIN_CAMERAS` cameras.
    """
    tpose_dir, masks_dir = Path(tpose_dir), Path(masks_dir)
    if len(rig) < MIN_CAMERAS:
        raise ConfigError(f"a template needs at least {MIN_CAMERAS} cameras, the calibration has "
                          f"{len(rig)}")
    images, masks, image_paths, mask_paths = [], [], [], []
    for cam in rig:
        ip = _find_image(tpose_dir, cam.name, frame)
        if ip is None:
            raise FileFormatError(tpose_dir / cam.name, f"no T-pose image for camera "
                                  f"{cam.name!r} (expected {cam.name}/{frame:06d}.png)",
                                  camera=cam.name)
        mp = _find_image(masks_dir, cam.name, frame)
        if mp is None:
            raise FileFormatError(masks_dir / cam.name, f"no mask for camera {cam.name!r} "
                                  f"(expected {cam.name}/{frame:06d}.png)", camera=cam.name)
        img, mask = read_rgb(ip, camera=cam.name), read_mask(mp, camera=cam.name)
        for what, path, arr in (("image", ip, img), ("mask", mp, mask)):
            if (arr.shape[1], arr.shape[0]) != tuple(cam.image_size):
                raise FileFormatError(path, f"{what} is {arr.shape[1]}x{arr.shape[0]} px, the "
                                      f"calibration says {cam.width}x{cam.height}",
                                      camera=cam.name)
        images.append(img)
        masks.append(mask)
        image_paths.append(ip)
        mask_paths.append(mp)
    return PhotoSet(rig, images, masks, image_paths, mask_paths)


MAX_GREEN_IN_MASK = 0.2
"""A mask whose pixels are more than this fraction green-screen coloured covers background."""


def green_fraction(image: np.ndarray, mask: np.ndarray) -> float:
    """Fraction of the mask's pixels that have the green screen's colour (saturated green)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    green = (hsv[..., 0] >= 35) & (hsv[..., 0] <= 85) & (hsv[..., 1] >= 90) & (hsv[..., 2] >= 40)
    m = np.asarray(mask, dtype=bool)
    return float(green[m].mean()) if m.any() else 0.0


def check_masks(photos: PhotoSet) -> None:
    """Raise :class:`FileFormatError` for a mask that is empty or covers green background.

    Masks that disagree with each other (another frame, a wrong camera) are found later, when
    the hull is projected back (``capture.template.hull.check_silhouettes``).
    """
    mask_paths: Sequence[Path | None] = photos.mask_paths or [None] * len(photos)
    for cam, img, mask, path in zip(photos.cameras, photos.images, photos.masks, mask_paths,
                                    strict=True):
        area = float(np.mean(mask))
        if area < 1e-4:
            raise FileFormatError(path, "the mask is empty: the subject is not visible in this "
                                        "camera", camera=cam.name)
        g = green_fraction(img, mask)
        if g > MAX_GREEN_IN_MASK:
            raise FileFormatError(path, f"{100 * g:.0f} % of the mask shows the green screen: "
                                        "the mask does not match this camera's photo (another "
                                        "frame or camera?)", camera=cam.name)


# ----------------------------------------------------------------------------------------------
# sparse reconstruction
@dataclass
class SparseConfig:
    """How :func:`sparse_points` runs COLMAP."""

    max_features: int = 4000
    """SIFT features per image (inside the mask)."""
    detector: str = "opencv"
    """``'opencv'``: OpenCV's SIFT (about 5x faster on the CPU), imported into COLMAP's
    database as RootSIFT; ``'colmap'``: COLMAP's own SIFT extraction."""
    contrast_threshold: float = 0.01
    """OpenCV SIFT's contrast threshold (``detector='opencv'``)."""
    max_pair_angle_deg: float | None = 95.0
    """With known poses, match only camera pairs whose optical axes differ by less than this
    (wider pairs share almost no features on a person); ``None`` matches every pair."""
    crop: bool = True
    """Cut each image to its mask's bounding box (plus a margin) before extracting features;
    the cameras' principal points move with it (``Camera.cropped``)."""
    max_reprojection_px: float = 2.0
    """Points whose mean reprojection error exceeds this are dropped."""
    min_track_length: int = 3
    """Points seen by fewer images are dropped (two-view points are unreliable)."""
    num_threads: int = 2
    """CPU threads for extraction and matching."""
    seed: int = 0
    """Seed of COLMAP's RANSAC and triangulation (the same photos give the same points)."""
    known_poses: bool = True
    """Triangulate with the rig's poses fixed; ``False`` runs full incremental SfM."""


@dataclass
class SparseResult:
    """Triangulated points of :func:`sparse_points` (P points)."""

    points: np.ndarray
    """``(P, 3)`` world positions, metres."""
    colors: np.ndarray
    """``(P, 3)`` uint8 RGB."""
    errors_px: np.ndarray
    """``(P,)`` mean reprojection error."""
    track_lengths: np.ndarray
    """``(P,)`` number of images that see each point."""
    n_features: dict[str, int]
    """SIFT features per camera."""
    elapsed_s: float
    method: str
    """``'triangulation (poses fixed)'`` or ``'incremental SfM'``."""
    n_pairs: int = 0
    """Image pairs matched."""


_CROP_MARGIN_PX = 24
"""Margin around the mask's bounding box kept by ``SparseConfig.crop`` (covers the 4 px mask
dilation and SIFT's support at the silhouette)."""


def _cropped(photos: PhotoSet) -> PhotoSet:
    """The photo set cut to each mask's bounding box plus :data:`_CROP_MARGIN_PX`."""
    cams, images, masks = [], [], []
    for cam, img, mask in zip(photos.cameras, photos.images, photos.masks, strict=True):
        ys, xs = np.nonzero(mask)
        h, w = mask.shape
        x0, y0 = max(int(xs.min()) - _CROP_MARGIN_PX, 0), max(int(ys.min()) - _CROP_MARGIN_PX, 0)
        x1 = min(int(xs.max()) + _CROP_MARGIN_PX + 1, w)
        y1 = min(int(ys.max()) + _CROP_MARGIN_PX + 1, h)
        cams.append(cam.cropped(x0, y0, x1 - x0, y1 - y0))
        images.append(np.ascontiguousarray(img[y0:y1, x0:x1]))
        masks.append(np.ascontiguousarray(mask[y0:y1, x0:x1]))
    return PhotoSet(Rig(cams, photos.rig.trigger, photos.rig.world), images, masks,
                    photos.image_paths, photos.mask_paths)


def _write_workspace(photos: PhotoSet, root: Path) -> tuple[Path, Path, list[str]]:
    """Images (background blacked out) and COLMAP masks (``<image>.png``) under ``root``."""
    image_dir, mask_dir = root / "images", root / "masks"
    image_dir.mkdir()
    mask_dir.mkdir()
    names = []
    for cam, img, mask in zip(photos.cameras, photos.images, photos.masks, strict=True):
        name = f"{cam.name}.png"
        keep = _feature_mask(mask)
        cv2.imwrite(str(image_dir / name), cv2.cvtColor(img * keep[..., None], cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
        cv2.imwrite(str(mask_dir / f"{name}.png"), keep.astype(np.uint8) * 255)
        names.append(name)
    return image_dir, mask_dir, names


def _feature_mask(mask: np.ndarray) -> np.ndarray:
    """Where features are kept: the mask dilated by 4 px (features on the silhouette edge,
    whose support straddles it, are kept; the background is blacked out)."""
    return cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0


def opencv_sift(image: np.ndarray, mask: np.ndarray, max_features: int, *,
                contrast_threshold: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors in COLMAP's database conventions.

    Returns ``(keypoints (P, 4) float32: x, y (COLMAP pixels: centre of the top-left pixel at
    (0.5, 0.5)), scale (sigma, px), orientation (rad)), descriptors (P, 128) uint8)``; the
    descriptors are RootSIFT (L1-normalised, square root) scaled by 512 and clipped to 255 as
    COLMAP stores its own (``Normalization.L1_ROOT``), so COLMAP's matcher and its distance
    thresholds apply unchanged. The image's background (outside ``mask``) is blacked out.
    ``contrast_threshold`` is OpenCV's (0.04 by default; 0.01 finds about twice the features on
    the simulated subject's cloth, for 1.7x the triangulated points).
    """
    keep = _feature_mask(mask)
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) * keep
    # precise upscaling: the default 2x upsampling shifts keypoints by +0.25 px (measured here
    # as points 0.1 mm deeper than the true surface)
    sift = cv2.SIFT_create(  # type: ignore[attr-defined]  # missing from cv2's stubs
        nfeatures=max_features, contrastThreshold=contrast_threshold,
        enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(grey, keep.astype(np.uint8) * 255)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
    kp = np.array([(k.pt[0] + 0.5, k.pt[1] + 0.5, k.size / 2.0, -np.radians(k.angle))
                   for k in kps], dtype=np.float32)
    d = desc.astype(np.float64)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    d = np.minimum(np.rint(512.0 * np.sqrt(d)), 255.0).astype(np.uint8)
    return kp, d


def camera_pairs(cameras: list[Camera], max_angle_deg: float) -> list[tuple[int, int]]:
    """Index pairs ``(i, j)``, ``i < j``, of cameras whose optical axes differ by less than
    ``max_angle_deg`` (each camera keeps at least its two nearest by that angle)."""
    z = np.stack([np.asarray(c.R_cam_world, dtype=np.float64)[2] for c in cameras])  # (C, 3)
    ang = np.degrees(np.arccos(np.clip(z @ z.T, -1.0, 1.0)))
    np.fill_diagonal(ang, np.inf)
    ok = ang < max_angle_deg
    for i, order in enumerate(np.argsort(ang, axis=1)):
        ok[i, order[:2]] = True
    ok |= ok.T
    return [(i, j) for i in range(len(cameras)) for j in range(i + 1, len(cameras)) if ok[i, j]]


def _database_with_known_cameras(db_path: Path, photos: PhotoSet, names: list[str]):
    """A COLMAP database holding the rig's cameras (known intrinsics) and one image each."""
    import pycolmap

    from rig.formats.colmap import camera_to_colmap_params

    db = pycolmap.Database.open(str(db_path))
    for i, (cam, name) in enumerate(zip(photos.cameras, names, strict=True)):
        model, params = camera_to_colmap_params(cam)
        ccam = pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=params,
                               camera_id=i + 1)
        ccam.has_prior_focal_length = True
        db.write_camera(ccam, use_camera_id=True)
        db.write_image(pycolmap.Image(name=name, camera_id=i + 1, image_id=i + 1),
                       use_image_id=True)
    db.close()


def _extract(photos: PhotoSet, db_path: Path, image_dir: Path, mask_dir: Path,
             names: list[str], cfg: SparseConfig) -> None:
    import pycolmap

    if cfg.detector == "opencv":
        db = pycolmap.Database.open(str(db_path))
        for i, (img, mask) in enumerate(zip(photos.images, photos.masks, strict=True)):
            kp, desc = opencv_sift(img, mask, cfg.max_features,
                                   contrast_threshold=cfg.contrast_threshold)
            db.write_keypoints(i + 1, kp)
            db.write_descriptors(i + 1, pycolmap.FeatureDescriptors(
                pycolmap.FeatureExtractorType.SIFT, desc))
        db.close()
        return
    if cfg.detector != "colmap":
        raise ConfigError(f"unknown feature detector {cfg.detector!r} (opencv or colmap)")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = cfg.num_threads
    extraction.sift.max_num_features = cfg.max_features
    reader = pycolmap.ImageReaderOptions()
    reader.mask_path = str(mask_dir)
    pycolmap.extract_features(db_path, image_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.PER_IMAGE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)


def _match(photos: PhotoSet, db_path: Path, root: Path, names: list[str],
           cfg: SparseConfig) -> int:
    """Match (and verify) the image pairs; returns the number of pairs."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = cfg.num_threads
    verify = pycolmap.TwoViewGeometryOptions()
    verify.ransac.random_seed = cfg.seed
    if cfg.known_poses and cfg.max_pair_angle_deg is not None:
        pairs = camera_pairs(photos.cameras, cfg.max_pair_angle_deg)
        pair_file = root / "pairs.txt"
        pair_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_file)
        pycolmap.match_image_pairs(db_path, matching_options=matching, pairing_options=pairing,
                                   verification_options=verify, device=pycolmap.Device.cpu)
        return len(pairs)
    pycolmap.match_exhaustive(db_path, matching_options=matching, verification_options=verify,
                              device=pycolmap.Device.cpu)
    n = len(names)
    return n * (n - 1) // 2


def sparse_points(photos: PhotoSet, config: SparseConfig | None = None, *,
                  workdir: str | Path | None = None) -> SparseResult:
    """SIFT, matching and triangulation of the T-pose photos with pycolmap.

    With ``known_poses`` (default) the rig's intrinsics and poses are held fixed: the
    reconstruction is ``rig.formats.colmap.rig_to_reconstruction`` and COLMAP only triangulates;
    only neighbouring cameras are matched (``max_pair_angle_deg``). Otherwise incremental SfM
    estimates the poses (scale and frame arbitrary) from exhaustive matches.
    """
    import pycolmap

    from rig.formats.colmap import rig_to_reconstruction

    cfg = config or SparseConfig()
    t0 = time.perf_counter()
    work = _cropped(photos) if cfg.crop else photos
    tmp = Path(tempfile.mkdtemp(prefix="template-colmap-", dir=workdir))
    try:
        image_dir, mask_dir, names = _write_workspace(work, tmp)
        db_path = tmp / "database.db"
        if cfg.known_poses:
            _database_with_known_cameras(db_path, work, names)
        elif cfg.detector == "opencv":
            raise ConfigError("SparseConfig(known_poses=False) needs detector='colmap' (COLMAP "
                              "must create the cameras itself)")
        _extract(work, db_path, image_dir, mask_dir, names, cfg)
        n_pairs = _match(work, db_path, tmp, names, cfg)
        db = pycolmap.Database.open(str(db_path))
        n_features = {}
        for image in db.read_all_images():
            n_features[Path(image.name).stem] = int(db.num_keypoints_for_image(image.image_id))
        db.close()
        out = tmp / "sparse"
        out.mkdir()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = cfg.num_threads
        options.random_seed = cfg.seed
        options.triangulation.random_seed = cfg.seed
        if cfg.known_poses:
            rec = rig_to_reconstruction(work.rig, image_names=names)
            rec = pycolmap.triangulate_points(rec, db_path, image_dir, out, options=options)
            method = "triangulation (poses fixed)"
        else:
            models = pycolmap.incremental_mapping(db_path, image_dir, out, options=options)
            if not models:
                raise ConfigError("incremental SfM registered no images: too few matches "
                                  "between the T-pose photos")
            rec = max(models.values(), key=lambda r: r.num_reg_images())
            method = "incremental SfM"
        pts, cols, errs, tracks = [], [], [], []
        for p in rec.points3D.values():
            pts.append(np.asarray(p.xyz, dtype=np.float64))
            cols.append(np.asarray(p.color, dtype=np.uint8))
            errs.append(float(p.error))
            tracks.append(int(p.track.length()))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    points = np.array(pts).reshape(-1, 3)
    colors = np.array(cols, dtype=np.uint8).reshape(-1, 3)
    errors = np.array(errs)
    lengths = np.array(tracks, dtype=np.int64)
    keep = (errors <= cfg.max_reprojection_px) & (lengths >= cfg.min_track_length)
    # COLMAP's point ids follow its threads' order: sort for a reproducible order
    order = np.lexsort(points[keep].T[::-1]) if keep.any() else np.zeros(0, dtype=np.int64)
    return SparseResult(points[keep][order], colors[keep][order], errors[keep][order],
                        lengths[keep][order], n_features, time.perf_counter() - t0, method,
                        n_pairs)


def dense_available() -> bool:
    """True when pycolmap was built with CUDA (``patch_match_stereo`` needs it)."""
    try:
        import pycolmap
    except ImportError:
        return False
    return bool(getattr(pycolmap, "has_cuda", False))
