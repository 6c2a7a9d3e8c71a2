"""Keying accuracy on the hard cases (issue 16): IoU per failure class, with and without plates.

Renders (or reuses) a take of :mod:`rig.sim.keying_cases` (near-black and green-tinted clothing,
hard and soft cast shadows, contact shadows, spill, uneven light, fast motion blur, supersampled
optics, the Bayer round trip; truth at the 50 % coverage edge), keys it with ``studio key``'s
library entry (:func:`capture.keying.cli.run_key`, which reads only the frames and the plates,
never ``ground_truth/``) once with the take's empty-studio plates and once with the background
estimated from the take (``--estimate``: what a take without plates gets), then scores the
written masks against the truth.

Every misclassified pixel is given to one failure class, the first that applies:
``motion_blur`` (the motion smears the edge there: the truth's coverage differs by more than 0.1
from the mid-exposure pose's), ``boundary`` (a pixel of the true outline or next to it: its 3x3
neighbourhood holds both truth labels), ``dark_clothing`` (foreground on near-black clothing),
``green_clothing`` (foreground on green-tinted clothing), ``shadow`` (background darker than the
empty studio by 15 %: cast and contact shadows), ``other``. Per class: error pixels per frame
(mean, worst) and the IoU lost to them (the frame's IoU with that class's errors corrected, less
its IoU; mean, worst). Also: mean and worst IoU, the boundary error (misclassified pixels per
pixel of the true outline) and the soft matte's mean absolute error against the true coverage on
the pixels the edge crosses (0 < coverage < 1). Then, on the motion-blurred pixels, what the
linear-mix model can give with what the keyer cannot know taken from the truth
(:func:`blur_limit`). And the errors by the way the true edge faces (:func:`edge_facing`: up,
down or sideways in the image), missed foreground and extra foreground apart: light from above
and the floor's bounce bias the matte differently on upper and lower rims.

With ``--video CRF [CRF ...]`` the take is also encoded as a user's cameras would record it,
H.264 in 4:2:0 with x264 (preset medium) at each constant rate factor (18 is x264's "visually
lossless", 23 its default), the plates as ``background/<camera>.mp4``, and keyed from the
videos (:func:`encode_take`): with the plates and the motion key as ``studio key`` runs by
default (the chroma rebuilt from the luma, the coding error in the noise model:
:mod:`capture.keying.codec`), the same with ``--codec-noise off``, and with the estimated
background. With ``--jpeg QUALITY [...]`` the frames and plates are written as JPEG files
(OpenCV's libjpeg, 4:2:0) and keyed as ``studio key`` reads them (FFmpeg's decode, the chroma
rebuilt), with ``--codec-noise off``, and, for comparison, as libjpeg decodes them (its
interpolated chroma) with the same coding error. With ``--drift R G B`` the frames (not the
plates) are scaled by those gains in linear light, a white balance and exposure that changed
between the plates and the take (a webcam's automatic modes), and keyed against the original
plates with the screen re-measured in every frame (``KeyConfig.balance``, as ``studio key``
does) and without. With ``--tint A`` the frames' red is scaled by ``1 + A x`` and their blue
by ``1 - A x`` in linear light, ``x`` from -1 at the frame's left edge to +1 at its right: a
light changed differently across the set, which the balance fits as a tint field
(:func:`capture.keying.matte.screen_gains`); keyed the same two ways. With ``--marks N``
the take is rendered again (beside it, ``..._marksN``) with N tracking crosses of grey tape
on the screen (:attr:`rig.sim.studio_scene.StudioSceneConfig.tape_marks`), in its plates
and frames alike, and keyed with its plates and estimated, with the motion key, and with the take
``MOVED_PLATES_PX`` (1.5, 0.5) px off its plates (:func:`shift_plates`, a bumped camera),
which ``studio key`` finds and moves the plates by (``key.json``'s ``shift_px``).

    .venv/bin/python -m bench.bench_keying_cases [--take DIR] [--out bench/results] [--quick]
        [--seed 0] [--no-motion-blur] [--video 18 23] [--jpeg 90] [--drift 1.15 1 0.85]
        [--tint 0.15] [--marks 16] [--markdown] [--before OTHER.json]

Writes ``OUT/keying_cases.json`` (``--quick``: ``keying_cases_quick.json``; ``--no-motion-blur``:
``..._noblur.json``, the take rendered with one sub-frame) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rig.fileio import atomic_write_text
from rig.geometry.distance_crops import signed_distance

CLASSES = ("motion_blur", "boundary", "dark_clothing", "green_clothing", "shadow", "other")
MODES = {"plates": (False, False), "estimated": (True, False),
         "plates+motion": (False, True), "estimated+motion": (True, True)}
"""Mode -> (``estimate``, ``motion``): ``studio key --estimate`` (the background estimated
from the take), and ``--shutter`` set to the take's exposure (the camera setting a user knows:
half the frame interval), which keys every frame again with its motion smear measured against
its neighbours. The take without motion blur runs the first two only."""


def take_config(quick: bool, motion_blur: bool = True, tape_marks: int = 0):
    """The take's config: the full or the quick one; ``motion_blur`` False renders one
    sub-frame per frame (the same take without motion blur); ``tape_marks`` tracking crosses
    on the screen."""
    from rig.sim.keying_cases import KeyingCasesConfig

    if quick:
        cfg = KeyingCasesConfig(n_cameras=2, n_frames=2, image_size=(384, 384),
                                blur_subframes=4, n_vertices=3000, texture_size_px=512,
                                context_frames=1, tape_marks=tape_marks)
    else:
        cfg = KeyingCasesConfig(context_frames=1, tape_marks=tape_marks)
    return cfg if motion_blur else replace(cfg, blur_subframes=1)


def ensure_take(take: Path, quick: bool, seed: int, motion_blur: bool = True,
                tape_marks: int = 0) -> Path:
    """The hard-case take at ``take``, rendered unless one of the same config and seed is
    there."""
    cfg = take_config(quick, motion_blur, tape_marks)
    info = take / "ground_truth" / "cases.json"
    if info.is_file():
        have = json.loads(info.read_text())
        if have.get("seed") == seed and have.get("config") == json.loads(json.dumps(asdict(cfg))):
            return take
    from rig.sim.keying_cases import write_keying_cases

    t0 = time.perf_counter()
    write_keying_cases(take, cfg, seed=seed, overwrite=True, progress=print)
    print(f"rendered the take in {time.perf_counter() - t0:.0f} s")
    return take


def _read(path: Path, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
    img = cv2.imread(str(path), flags) if path.is_file() else None
    if img is None:
        print(f"error: {path}: cannot read the image (a take of rig.sim.keying_cases has "
              f"every frame, mask, coverage and class image)", file=sys.stderr)
        raise SystemExit(2)
    return img


def attribute_errors(pred: np.ndarray, truth: np.ndarray, classes: np.ndarray
                     ) -> np.ndarray:
    """(H, W) int8 class index into :data:`CLASSES` of every misclassified pixel (-1 where
    ``pred`` (H, W) bool agrees with ``truth`` (H, W) bool); ``classes``: the take's bit flags."""
    from rig.sim.keying_cases import BLUR, DARK, GREEN, SHADOW

    k = np.ones((3, 3), np.uint8)
    t8 = truth.astype(np.uint8)
    edge = cv2.dilate(t8, k).astype(bool) & ~cv2.erode(t8, k).astype(bool)
    out = np.full(truth.shape, -1, np.int8)
    err = pred ^ truth
    order = [(classes & BLUR) > 0, edge, (classes & DARK) > 0, (classes & GREEN) > 0,
             (classes & SHADOW) > 0, np.ones_like(truth)]
    todo = err.copy()
    for i, region in enumerate(order):
        sel = todo & region
        out[sel] = i
        todo &= ~sel
    return out


FACINGS = ("up", "down", "side")


def edge_facing(truth: np.ndarray, sigma_px: float = 2.0) -> np.ndarray:
    """(H, W) int8 index into :data:`FACINGS` of the way the true edge near each pixel faces,
    -1 where it is diagonal or undefined: the outward normal is the gradient of the truth's
    signed distance (:func:`rig.geometry.distance_crops.signed_distance`, negative inside,
    smoothed ``sigma_px``); "up" where its image y component is below -0.7 (the edge faces the
    top of the image), "down" above 0.7, "side" where its x component exceeds 0.7 in size."""
    if not truth.any():
        return np.full(truth.shape, -1, np.int8)
    gy, gx = np.gradient(cv2.GaussianBlur(signed_distance(truth), (0, 0), sigma_px))
    norm = np.maximum(np.hypot(gx, gy), 1e-6)
    nx, ny = gx / norm, gy / norm
    out = np.full(truth.shape, -1, np.int8)
    out[np.abs(nx) > 0.7] = 2
    out[ny < -0.7] = 0
    out[ny > 0.7] = 1
    return out


def score_frame(pred: np.ndarray, truth: np.ndarray, classes: np.ndarray,
                alpha: np.ndarray | None, coverage: np.ndarray) -> dict:
    """Scores of one frame (see the module docstring)."""
    union = max(int((pred | truth).sum()), 1)
    inter = int((pred & truth).sum())
    iou = inter / union
    cls = attribute_errors(pred, truth, classes)
    cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    outline = truth & ~cv2.erode(truth.astype(np.uint8), cross).astype(bool)
    row: dict[str, Any] = {"iou": iou, "errors": {}, "iou_loss": {},
                           "boundary_error_px": float((pred ^ truth).sum()
                                                      / max(outline.sum(), 1))}
    for i, name in enumerate(CLASSES):
        sel = cls == i
        n = int(sel.sum())
        fixed = pred.copy()
        fixed[sel] = truth[sel]
        row["errors"][name] = n
        row["iou_loss"][name] = float((fixed & truth).sum() / max((fixed | truth).sum(), 1)) - iou
    facing = edge_facing(truth)
    row["by_facing"] = {name: {"missed": int((truth & ~pred & (facing == i)).sum()),
                               "extra": int((pred & ~truth & (facing == i)).sum())}
                        for i, name in enumerate(FACINGS)}
    if alpha is not None:
        band = (coverage > 0) & (coverage < 1)
        row["alpha_mae_edge"] = float(np.mean(np.abs(alpha[band] - coverage[band])))
    return row


def score_keyed(take: Path, keyed: Path) -> list[dict]:
    """Score every frame of ``take`` keyed into ``keyed`` (masks and, if written, mattes)."""
    info = json.loads((take / "ground_truth" / "cases.json").read_text())
    rows = []
    for cam in info["cameras"]:
        for f in info["frames"]:
            stem = f"{f:06d}.png"
            gt = take / "ground_truth"
            truth = _read(gt / "masks" / cam / stem, cv2.IMREAD_GRAYSCALE) > 127
            classes = _read(gt / "classes" / cam / stem, cv2.IMREAD_GRAYSCALE)
            coverage = _read(gt / "coverage" / cam / stem).astype(np.float32) / 65535.0
            pred = _read(keyed / cam / stem, cv2.IMREAD_GRAYSCALE) > 127
            alpha_png = keyed / "alpha" / cam / stem
            alpha = (_read(alpha_png, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
                     if alpha_png.is_file() else None)
            row = score_frame(pred, truth, classes, alpha, coverage)
            row.update(camera=cam, frame=f)
            rows.append(row)
    return rows


def unmix_alpha(lin: np.ndarray, bg: np.ndarray, fg: np.ndarray) -> np.ndarray:
    """(H, W) coverage ``a`` in [0, 1] of ``lin`` (H, W, 3) as the linear mix
    ``a fg + (1 - a) bg`` (least squares over the three channels; fg, bg (H, W, 3))."""
    c = fg - bg
    a = np.sum((lin - bg) * c, axis=-1) / np.maximum(np.sum(c * c, axis=-1), 1e-12)
    return np.clip(a, 0.0, 1.0).astype(np.float32)


def nearest_colour(lin: np.ndarray, where: np.ndarray) -> np.ndarray:
    """(H, W, 3): at every pixel the colour of ``lin`` (H, W, 3) at the nearest pixel where
    ``where`` (H, W) bool holds (Euclidean distance; ``where`` must hold somewhere)."""
    _, labels = cv2.distanceTransformWithLabels((~where).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(where)
    flat = np.zeros(int(labels.max()) + 1, np.int64)
    flat[labels[ys, xs]] = ys * where.shape[1] + xs
    return lin.reshape(-1, 3)[flat[labels]]


def blur_limit(take: Path, keyed: Path) -> dict:
    """What the linear-mix model can give on the motion-blurred pixels of ``take`` (keyed
    into ``keyed`` with the plates), with what the keyer cannot know taken from the truth.

    On the blurred pixels (the ``motion_blur`` class, 0 < coverage < 1) the keyed mask is
    replaced by (a) the truth: the IoU without blur errors; (b) ``unmix_alpha > 0.5`` against
    the plate's background model with ``F`` the colour of the nearest fully covered pixel
    (coverage 1 in the truth): the best a per-pixel unmix with a local foreground colour
    does. Also the median distance of the colour a blurred pixel implies for its foreground,
    ``(p - (1 - c) b) / c`` at true coverage ``c > 0.2``, from that nearest full pixel's, as a
    fraction of ``|F - b|``: how far the single-colour model is off in a smear. And where the
    blurred pixels' errors are: keyed foreground below coverage 0.5 (``outward``) or the
    other way (per frame), the outward ones' median coverage, and the fraction of them in the
    keyer's sure foreground (chroma distance, plate test included, above ``chroma_fg`` a
    pixel inside the coarse key), which its matte never solves."""
    from capture.keying.background import background_from_plates
    from capture.keying.matte import (
        KeyConfig,
        chroma_distance,
        erode,
        plate_corrected_distance,
    )
    from capture.keying.sensor import linearize
    from rig.sim.keying_cases import BLUR

    info = json.loads((take / "ground_truth" / "cases.json").read_text())
    key = KeyConfig()
    out: dict[str, list[float]] = {"keyed": [], "blur_as_truth": [], "unmix_nearest_full": [],
                                   "implied_fg_offset": []}
    outward, inward, out_cov, out_sure = [], [], [], []
    gt = take / "ground_truth"
    for cam in info["cameras"]:
        plate = cv2.cvtColor(_read(take / "background" / cam / "000000.png"), cv2.COLOR_BGR2RGB)
        model = background_from_plates(cam, [plate], key)
        bg = model.linear
        for f in info["frames"]:
            stem = f"{f:06d}.png"
            lin = linearize(cv2.cvtColor(_read(take / cam / stem), cv2.COLOR_BGR2RGB), key)
            cov = _read(gt / "coverage" / cam / stem).astype(np.float32) / 65535.0
            blur = ((_read(gt / "classes" / cam / stem, cv2.IMREAD_GRAYSCALE) & BLUR) > 0) \
                & (cov > 0) & (cov < 1)
            truth = cov >= 0.5
            pred = _read(keyed / cam / stem, cv2.IMREAD_GRAYSCALE) > 127
            fg = nearest_colour(lin, cov >= 0.999)
            for name, inside in (("keyed", pred), ("blur_as_truth", truth),
                                 ("unmix_nearest_full", unmix_alpha(lin, bg, fg) > 0.5)):
                m = np.where(blur, inside, pred)
                out[name].append(float((m & truth).sum() / max(int((m | truth).sum()), 1)))
            d = plate_corrected_distance(chroma_distance(lin, bg, key.eps), lin, bg, model.noise,
                                         key)
            sure = erode(d > key.chroma_key, key.core_erode_px) & (d > key.chroma_fg)
            wrong_out, wrong_in = blur & pred & ~truth, blur & ~pred & truth
            outward.append(int(wrong_out.sum()))
            inward.append(int(wrong_in.sum()))
            out_cov.extend(cov[wrong_out].tolist())
            out_sure.extend(sure[wrong_out].tolist())
            sel = blur & (cov > 0.2)
            implied = (lin[sel] - (1 - cov[sel, None]) * bg[sel]) / cov[sel, None]
            out["implied_fg_offset"].append(float(np.median(
                np.linalg.norm(implied - fg[sel], axis=-1)
                / np.maximum(np.linalg.norm(fg[sel] - bg[sel], axis=-1), 1e-6))))
    offset = out.pop("implied_fg_offset")
    summary: dict[str, dict[str, float]] = {
        name: {"mean": float(np.mean(v)), "worst": float(np.min(v))} for name, v in out.items()}
    summary["implied_fg_offset"] = {"median_of_frames": float(np.median(offset))}
    summary["errors"] = {"outward_mean": float(np.mean(outward)),
                         "inward_mean": float(np.mean(inward)),
                         "outward_coverage_median": float(np.median(out_cov)) if out_cov
                         else float("nan"),
                         "outward_in_sure_foreground": float(np.mean(out_sure)) if out_sure
                         else float("nan")}
    return summary


def summarise(rows: list[dict]) -> dict:
    ious = np.array([r["iou"] for r in rows])
    worst = rows[int(np.argmin(ious))]
    out: dict[str, Any] = {"frames": len(rows), "mean_iou": float(ious.mean()), "worst_iou": float(ious.min()),
           "worst_frame": f"{worst['camera']}/{worst['frame']:06d}",
           "boundary_error_px_mean": float(np.mean([r["boundary_error_px"] for r in rows])),
           "classes": {}}
    if all("alpha_mae_edge" in r for r in rows):
        out["alpha_mae_edge"] = float(np.mean([r["alpha_mae_edge"] for r in rows]))
    if all("by_facing" in r for r in rows):
        out["by_facing"] = {f: {k: float(np.mean([r["by_facing"][f][k] for r in rows]))
                                for k in ("missed", "extra")} for f in FACINGS}
    for name in CLASSES:
        e = np.array([r["errors"][name] for r in rows])
        loss = np.array([r["iou_loss"][name] for r in rows])
        out["classes"][name] = {"errors_mean": float(e.mean()), "errors_worst": int(e.max()),
                                "iou_loss_mean": float(loss.mean()),
                                "iou_loss_worst": float(loss.max())}
    return out


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def encode_take(take: Path, out: Path, crf: int) -> dict[str, list[str]]:
    """The take's frames as ``out/<camera>.mp4`` and its plates as
    ``out/background/<camera>.mp4``: H.264 4:2:0, x264 preset medium at ``crf``, 25 fps
    (the cameras as the frame readers list them; nothing of ``ground_truth/``). Returns each
    camera's frame file names in video order (the keyed video's frame ``i`` is the take's
    ``names[i]``)."""
    import av

    def write(path: Path, files: list[Path]) -> None:
        with av.open(str(path), "w") as container:
            st = container.add_stream("libx264", rate=25)
            cc = st.codec_context
            first = _read(files[0])
            cc.height, cc.width = first.shape[:2]
            cc.pix_fmt, cc.options = "yuv420p", {"crf": str(crf), "preset": "medium"}
            for f in files:
                rgb = np.ascontiguousarray(_read(f, cv2.IMREAD_COLOR)[..., ::-1])
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
                for packet in st.encode(frame):
                    container.mux(packet)
            for packet in st.encode():
                container.mux(packet)

    from rig.formats.frames import ImageFolderSource

    (out / "background").mkdir(parents=True, exist_ok=True)
    names = {}
    for cam in ImageFolderSource(take).cameras:  # as studio key finds them
        files = sorted((take / cam).glob("*.png"))
        names[cam] = [f.name for f in files]
        write(out / f"{cam}.mp4", files)
        write(out / "background" / f"{cam}.mp4", sorted((take / "background" / cam).glob("*.png")))
    return names


def encode_jpeg(take: Path, out: Path, quality: int, decode: bool = False) -> None:
    """The take's frames and plates as JPEG files at ``quality`` (OpenCV's libjpeg, 4:2:0),
    the same names with ``.jpg`` (cameras as the frame readers list them). ``decode``: as PNG
    files of libjpeg's decode of those JPEGs instead (its interpolated chroma), what keying
    JPEGs read by OpenCV gives."""
    from rig.formats.frames import ImageFolderSource

    for cam in ImageFolderSource(take).cameras:
        for sub in (cam, f"background/{cam}"):
            (out / sub).mkdir(parents=True, exist_ok=True)
            for f in sorted((take / sub).glob("*.png")):
                ok, buf = cv2.imencode(".jpg", _read(f, cv2.IMREAD_COLOR),
                                       [cv2.IMWRITE_JPEG_QUALITY, quality])
                assert ok, f
                if decode:
                    cv2.imwrite(str(out / sub / f.name), cv2.imdecode(buf, cv2.IMREAD_COLOR))
                else:
                    (out / sub / f"{f.stem}.jpg").write_bytes(buf.tobytes())


def drift_take(take: Path, out: Path, gains: tuple[float, float, float],
               tint: float = 0.0) -> None:
    """The take's frames scaled by ``gains`` (R, G, B) in linear light (sRGB, the simulator's
    tone curve; rounded back to 8 bits), red also by ``1 + tint x`` and blue by
    ``1 - tint x`` (``x`` -1 at the left edge, +1 at the right), its plates as they are."""
    import shutil

    from capture.keying.sensor import linear_to_tone, tone_to_linear_lut
    from rig.formats.frames import ImageFolderSource

    lut = tone_to_linear_lut("srgb", 2.2, 8)
    for cam in ImageFolderSource(take).cameras:
        (out / cam).mkdir(parents=True, exist_ok=True)
        shutil.copytree(take / "background" / cam, out / "background" / cam)
        for f in sorted((take / cam).glob("*.png")):
            rgb = _read(f, cv2.IMREAD_COLOR)[..., ::-1]
            lin = lut[rgb] * np.asarray(gains, np.float32)
            if tint:
                x = np.linspace(-1.0, 1.0, lin.shape[1], dtype=np.float32)[None, :]
                lin[..., 0] *= 1 + tint * x
                lin[..., 2] *= 1 - tint * x
            cv2.imwrite(str(out / cam / f.name),
                        linear_to_tone(np.clip(lin, 0, 1), "srgb", 2.2)[..., ::-1])


def _drift_modes(take: Path, keyed_root: Path, gains: tuple[float, float, float],
                 shutter: float | None, tint: float = 0.0) -> dict:
    """``--drift``'s and ``--tint``'s rows (module doc): mode -> the same record as the image
    modes'."""
    import shutil

    from capture.keying.matte import KeyConfig

    frames = keyed_root / ("tint" if tint else "drift")
    if frames.exists():
        shutil.rmtree(frames)
    drift_take(take, frames, gains, tint)
    name = f"tint +-{tint:g}" if tint else "drift " + " ".join(f"{g:g}" for g in gains)
    out: dict = {}
    for label, balance in (("plates+motion", True), ("plates+motion, no balance", False)):
        mode = f"{name}: {label}"
        out[mode] = _key_and_score(frames, keyed_root / _folder(mode), take, None,
                                   shutter=shutter, key_config=KeyConfig(balance=balance))
    return out


def _folder(mode: str) -> str:
    """The folder a mode's masks are keyed into (its label without spaces and punctuation)."""
    return mode.replace(" ", "_").replace(":", "").replace(",", "")


def _key_and_score(source: Path, keyed: Path, take: Path, names: dict[str, list[str]] | None,
                   **options) -> dict:
    """Key ``source`` into ``keyed`` (``studio key``'s library entry) and score it; ``names``:
    each camera's take file names in video order (a video's frame ``i`` is ``names[i]``)."""
    import shutil

    from capture.keying.cli import run_key

    renamed = keyed.with_name(keyed.name + "_frames")
    for d in (keyed, renamed):
        if d.exists():
            shutil.rmtree(d)
    t0 = time.perf_counter()
    n = run_key(source, keyed, workers=1, soft=True, progress=False, **options).keyed
    sec = time.perf_counter() - t0
    scored = keyed
    if names is not None:
        for cam, files in names.items():
            for sub in ("", "alpha"):
                (renamed / sub / cam).mkdir(parents=True)
                for i, name in enumerate(files):
                    shutil.copy(keyed / sub / cam / f"{i:06d}.png", renamed / sub / cam / name)
        scored = renamed
    rows = score_keyed(take, scored)
    return {"summary": summarise(rows), "per_frame": rows, "key_s_per_frame": sec / max(n, 1)}


def _video_modes(take: Path, keyed_root: Path, crfs: list[int], shutter: float) -> dict:
    """``--video``'s rows (module doc): mode -> the same record as the image modes'."""
    import shutil

    out: dict = {}
    for crf in crfs:
        videos = keyed_root / f"h264_crf{crf}"
        if videos.exists():
            shutil.rmtree(videos)
        names = encode_take(take, videos, crf)
        for label, estimate, noise in (("plates+motion", False, "auto"),
                                       ("plates+motion, --codec-noise off", False, 0.0),
                                       ("estimated+motion", True, "auto")):
            mode = f"h264 crf {crf}: {label}"
            out[mode] = _key_and_score(videos, keyed_root / _folder(mode), take, names,
                                       estimate=estimate,
                                       shutter=shutter, codec_noise=noise)
    return out


def _jpeg_modes(take: Path, keyed_root: Path, qualities: list[int], shutter: float) -> dict:
    """``--jpeg``'s rows (module doc): mode -> the same record as the image modes'."""
    import shutil

    from capture.keying.cli import AUTO_CODEC_NOISE

    out: dict = {}
    for q in qualities:
        jpegs, decoded = keyed_root / f"jpeg_q{q}", keyed_root / f"jpeg_q{q}_libjpeg"
        for d in (jpegs, decoded):
            if d.exists():
                shutil.rmtree(d)
        encode_jpeg(take, jpegs, q)
        encode_jpeg(take, decoded, q, decode=True)
        for label, source, noise in (
                ("plates+motion", jpegs, "auto"),
                ("plates+motion, --codec-noise off", jpegs, 0.0),
                (f"plates+motion, decoded by libjpeg, --codec-noise {AUTO_CODEC_NOISE:g}",
                 decoded, AUTO_CODEC_NOISE)):
            mode = f"jpeg q{q}: {label}"
            out[mode] = _key_and_score(source, keyed_root / _folder(mode), take, None,
                                       shutter=shutter, codec_noise=noise)
    return out


def run(take: Path, quick: bool = False, seed: int = 0, keyed_root: Path | None = None,
        motion_blur: bool = True, video_crfs: list[int] | None = None,
        jpeg_qualities: list[int] | None = None,
        drift: tuple[float, float, float] | None = None, tint: float | None = None,
        marks: int = 0) -> dict:

    ensure_take(take, quick, seed, motion_blur)
    keyed_root = keyed_root or take.parent / f"{take.name}_keyed"
    res: dict = {"take": str(take), "seed": seed, "quick": quick, "motion_blur": motion_blur,
                 "commit": _commit(),
                 "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                             "opencv": cv2.__version__},
                 "modes": {}}
    shutter = take_config(quick, motion_blur).shutter_fraction
    for mode, (estimate, motion) in MODES.items():
        if motion and not motion_blur:
            continue
        res["modes"][mode] = _key_and_score(take, keyed_root / mode, take, None,
                                            estimate=estimate,
                                            shutter=shutter if motion else None)
    if motion_blur:
        res["blur_limit"] = blur_limit(take, keyed_root / "plates")
        res["blur_limit_motion"] = blur_limit(take, keyed_root / "plates+motion")
    if video_crfs:
        res["modes"].update(_video_modes(take, keyed_root, video_crfs,
                                         shutter if motion_blur else None))
    if jpeg_qualities:
        res["modes"].update(_jpeg_modes(take, keyed_root, jpeg_qualities,
                                        shutter if motion_blur else None))
    if drift:
        res["modes"].update(_drift_modes(take, keyed_root, drift,
                                         shutter if motion_blur else None))
    if tint:
        res["modes"].update(_drift_modes(take, keyed_root, (1.0, 1.0, 1.0),
                                         shutter if motion_blur else None, tint))
    if marks:
        res["modes"].update(_marks_modes(take, keyed_root, quick, seed, motion_blur, marks))
    return res


def _marks_modes(take: Path, keyed_root: Path, quick: bool, seed: int, motion_blur: bool,
                 marks: int) -> dict:
    """``--marks``'s rows (module doc): the take rendered again with tracking crosses on its
    screen (beside ``take``), keyed with its plates and estimated, with the motion key."""
    marked = ensure_take(take.with_name(f"{take.name}_marks{marks}"), quick, seed,
                         motion_blur, marks)
    shutter = take_config(quick, motion_blur).shutter_fraction if motion_blur else None
    out: dict = {}
    for label, estimate in (("plates+motion", False), ("estimated+motion", True)):
        mode = f"tape marks {marks}: {label}"
        out[mode] = _key_and_score(marked, keyed_root / _folder(mode), marked, None,
                                   estimate=estimate, shutter=shutter)
    moved = keyed_root / "marks_moved"
    shift_plates(marked, moved, MOVED_PLATES_PX)
    mode = (f"tape marks {marks}, the take {MOVED_PLATES_PX[0]:g} {MOVED_PLATES_PX[1]:g} px off "
            f"its plates: plates+motion")
    out[mode] = _key_and_score(moved, keyed_root / _folder(mode), marked, None, shutter=shutter)
    out[mode]["shift_px"] = [b["shift_px"] for b in json.loads(
        (keyed_root / _folder(mode) / "key.json").read_text())["backgrounds"]]
    return out


MOVED_PLATES_PX = (1.5, 0.5)
"""``--marks``: how far the take is moved against its plates in the last row (a bumped
camera)."""


def shift_plates(take: Path, out: Path, shift: tuple[float, float]) -> None:
    """``take``'s frames as they are and its plates with the scene moved by ``shift`` (dx, dy)
    px on the sensor: each plate moved (bilinear), sampled through the sensor's RGGB mosaic
    again and demosaiced (the colour filter stays with the sensor), so that the take is
    ``shift`` off its plates as after a bumped camera."""
    import shutil

    from capture.keying.sensor import demosaic
    from rig.formats.frames import ImageFolderSource
    from rig.sim.studio_scene import bayer_mosaic

    if out.exists():
        shutil.rmtree(out)
    warp = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float32)
    for cam in ImageFolderSource(take).cameras:
        shutil.copytree(take / cam, out / cam)
        (out / "background" / cam).mkdir(parents=True)
        for f in sorted((take / "background" / cam).glob("*.png")):
            rgb = _read(f, cv2.IMREAD_COLOR)[..., ::-1]
            moved = cv2.warpAffine(rgb, warp, rgb.shape[1::-1], flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
            cv2.imwrite(str(out / "background" / cam / f.name),
                        demosaic(bayer_mosaic(moved), "RGGB")[..., ::-1])


def print_table(res: dict) -> None:
    print(f"keying hard cases: take {res['take']} (seed {res['seed']}), commit {res['commit']}")
    for mode, m in res["modes"].items():
        s = m["summary"]
        print(f"\n{mode}: {s['frames']} frames, mean IoU {s['mean_iou']:.4f}, worst "
              f"{s['worst_iou']:.4f} ({s['worst_frame']}), boundary error "
              f"{s['boundary_error_px_mean']:.2f} px, matte MAE on the edge "
              f"{s.get('alpha_mae_edge', float('nan')):.3f}")
        print(f"  {'class':16s} {'err px mean':>12s} {'worst':>8s} {'IoU loss mean':>14s} "
              f"{'worst':>8s}")
        for name, c in s["classes"].items():
            print(f"  {name:16s} {c['errors_mean']:12.0f} {c['errors_worst']:8d} "
                  f"{c['iou_loss_mean']:14.4f} {c['iou_loss_worst']:8.4f}")
        if "by_facing" in s:
            print("  errors a frame by the true edge's facing (missed / extra foreground): "
                  + ", ".join(f"{f} {v['missed']:.0f} / {v['extra']:.0f}"
                              for f, v in s["by_facing"].items()))
    if "blur_limit" in res:
        b = res["blur_limit"]
        print("\nmotion-blurred pixels (plates), IoU mean / worst: keyed "
              f"{b['keyed']['mean']:.4f} / {b['keyed']['worst']:.4f}; set to the truth "
              f"{b['blur_as_truth']['mean']:.4f} / {b['blur_as_truth']['worst']:.4f}; unmixed "
              "against the nearest fully covered pixel's colour "
              f"{b['unmix_nearest_full']['mean']:.4f} / {b['unmix_nearest_full']['worst']:.4f}; "
              "implied foreground off that colour by "
              f"{b['implied_fg_offset']['median_of_frames']:.2f} of the contrast (median)")
        for label, key in (("", "blur_limit"), (" with the motion key", "blur_limit_motion")):
            if key not in res:
                continue
            e = res[key]["errors"]
            print(f"  their errors per frame{label}: {e['outward_mean']:.0f} keyed foreground "
                  f"below coverage 0.5 (median coverage {e['outward_coverage_median']:.2f}, "
                  f"{100 * e['outward_in_sure_foreground']:.0f} % in the sure foreground), "
                  f"{e['inward_mean']:.0f} the other way")


def markdown(res: dict, label: str = "") -> str:
    """The doc's table rows: one per mode."""
    lines = ["| background | mean IoU | worst IoU | boundary err. | "
             + " | ".join(CLASSES) + " |",
             "|---" * (4 + len(CLASSES)) + "|"]
    for mode, m in res["modes"].items():
        s = m["summary"]
        cells = [f"{c['errors_mean']:.0f} / {c['errors_worst']} ({c['iou_loss_mean']:.4f})"
                 for c in s["classes"].values()]
        lines.append(f"| {label}{mode} | {s['mean_iou']:.4f} | {s['worst_iou']:.4f} | "
                     f"{s['boundary_error_px_mean']:.2f} px | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=Path, default=None,
                    help="where the rendered take lives (default bench/results/keying_cases_take"
                         "[_quick]); reused when its config and seed match")
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="2 cameras x 2 frames at 384 px")
    ap.add_argument("--seed", type=int, default=0, help="the take's seed")
    ap.add_argument("--no-motion-blur", action="store_true",
                    help="render the take with one sub-frame per frame (no motion blur; "
                         "files named ..._noblur)")
    ap.add_argument("--video", type=int, nargs="*", default=None, metavar="CRF",
                    help="also key the take encoded as H.264 4:2:0 at these x264 crf values")
    ap.add_argument("--jpeg", type=int, nargs="*", default=None, metavar="QUALITY",
                    help="also key the take written as JPEG files (OpenCV, 4:2:0) at these "
                         "qualities")
    ap.add_argument("--drift", type=float, nargs=3, default=None, metavar=("R", "G", "B"),
                    help="also key the take's frames scaled by these gains in linear light "
                         "against the original plates (white balance / exposure drift)")
    ap.add_argument("--tint", type=float, default=None, metavar="A",
                    help="also key the take's frames with red scaled by 1 + A x and blue by "
                         "1 - A x across the frame (x from -1 to 1) against the original "
                         "plates (a light changed differently across the set)")
    ap.add_argument("--marks", type=int, default=0, metavar="N",
                    help="also render the take with N tracking crosses of tape on the screen "
                         "(plates and frames alike) and key it")
    ap.add_argument("--markdown", action="store_true", help="also print the doc's table")
    ap.add_argument("--before", type=Path, default=None,
                    help="a keying_cases.json of another keyer on the same take: its rows "
                         "head the table, labelled 'before'")
    args = ap.parse_args(argv)
    suffix = ("_quick" if args.quick else "") + ("_noblur" if args.no_motion_blur else "")
    take = args.take or args.out / f"keying_cases_take{suffix}"
    res = run(take, quick=args.quick, seed=args.seed, motion_blur=not args.no_motion_blur,
              video_crfs=args.video, jpeg_qualities=args.jpeg,
              drift=tuple(args.drift) if args.drift else None, tint=args.tint,
              marks=args.marks)
    out = args.out / f"keying_cases{suffix}.json"
    atomic_write_text(out, json.dumps(res, indent=1) + "\n")
    print_table(res)
    if args.markdown:
        print()
        table = markdown(res, "after: " if args.before else "")
        if args.before:
            before = markdown(json.loads(args.before.read_text()), "before: ").splitlines()[2:]
            head = table.splitlines()
            table = "\n".join(head[:2] + before + head[2:])
        print(table)
    print(f"wrote {out}")
    return res


def bench(out_dir: Path | str = Path("bench/results"), quick: bool = False) -> dict:
    """``make bench``'s entry (bench/run_all.py): the take rendered and keyed into ``out_dir``."""
    return main(["--out", str(out_dir), "--video", "18", "--jpeg", "90",
                 "--drift", "1.38", "1.2", "1.02", "--tint", "0.15", "--marks", "16"]
                + (["--quick"] if quick else []))


if __name__ == "__main__":
    main()
