"""The two stages of a calibration whose lenses were calibrated beforehand, and which one
limits the result.

Stage 1 (the lenses, :mod:`calibrate.intrinsics`): each camera's own take, judged by its
views, its reprojection RMS against its corner noise, its coverage of the image (8 x 8 cells)
and mrcal's projection uncertainty of the lens (1 sigma per coordinate, at infinity, at the
worst image corner). A lens read from a file (``--intrinsics``) carries no figures.

Stage 2 (the extrinsics, :func:`calibrate.pipeline.calibrate_detections` with the lenses held
or as priors): the extrinsic take's reprojection RMS with those lenses, and the held-out
triangulation check (:func:`calibrate.quality.held_out_check`, which holds the same lenses).

Which one limits: both expressed in pixels of each camera. The lens's figure is its projection
uncertainty at the worst image corner, from its take alone (for a lens that entered the solve
as a prior, an upper bound: the extrinsic views refine it). The extrinsic stage's is the held-out triangulation
RMS (a 3D norm, so divided by sqrt(3) for one coordinate) seen from the camera at its median
board distance, ``rms / sqrt(3) x fx / depth``: how far a triangulated point of the volume
lands from the truth, in that camera's pixels. The larger of the two worst cameras limits. A
lens is usually the stronger where its take reached the image corners; the extrinsic figure
includes the corner noise and any lens error inside the views, so it is an upper bound on
the extrinsics' own share.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rig.geometry.rotations import rodrigues_to_matrix

#: an intrinsic take with fewer views is CHECK: a lens has 9 or more parameters, and each view
#: adds the board pose's 6 unknowns
MIN_TAKE_VIEWS = 10
#: an intrinsic take covering less of the image (8 x 8 cells with a corner) is CHECK: the take
#: exists to reach the image corners and edges, where the distortion is otherwise extrapolated
MIN_TAKE_COVERAGE = 0.6
#: projection uncertainty (1 sigma, px, worst image corner) above which a lens is CHECK, as in
#: the one-stage verdict (calibrate.quality.assess)
MAX_UNCERTAINTY_PX = 0.5


@dataclass
class StageSummary:
    lens_px: dict[str, float]
    """Per camera the lens's projection uncertainty (1 sigma per coordinate, worst image
    corner), px; NaN where unknown (a file's lens)."""
    lens_from: dict[str, str]
    """Per camera ``take``, ``file`` or ``extrinsic take`` (solved in the joint solve)."""
    extrinsic_px: dict[str, float]
    """Per camera the held-out triangulation RMS in its pixels (module docstring); empty
    without a held-out check."""
    limiting: str | None
    """``intrinsic``, ``extrinsic`` or ``None`` (cannot be told)."""
    text: str
    """One paragraph for people: which stage limits, with the figures."""
    reasons: list[str] = field(default_factory=list)
    """What to fix, as the verdict's reasons."""
    check: bool = False
    bad: bool = False


def median_board_depth_m(result, camera: int) -> float:
    """Median distance (camera z) of the board centre in ``camera``'s views, metres."""
    st = result.state_ref
    Rc = rodrigues_to_matrix(st.rt_cam_ref[camera, :3])
    z = []
    for o in result.observations:
        if o.camera == camera:
            rt = st.rt_ref_board[o.frame]
            p = rodrigues_to_matrix(rt[:3]) @ result.board.center_board + rt[3:]
            z.append((Rc @ p + st.rt_cam_ref[camera, 3:])[2])
    return float(np.median(z)) if z else float("nan")


def lens_reasons(lens, extrinsic_rms_px: float | None = None) -> tuple[list[str], bool, bool]:
    """(reasons, check, bad) of one lens's take (a file's lens: none)."""
    q = lens.quality
    if q is None:
        return [], False, False
    name, reasons, check, bad = lens.camera, [], False, False
    if q.views < MIN_TAKE_VIEWS:
        check = True
        reasons.append(f"{name}: its intrinsic take has only {q.views} board views "
                       f"(>= {2 * MIN_TAKE_VIEWS} recommended)")
    if q.coverage < MIN_TAKE_COVERAGE:
        check = True
        reasons.append(f"{name}: its intrinsic take covers {q.coverage:.0%} of the image; wave "
                       f"the board into the corners and along the edges (see its coverage map)")
    if np.isfinite(q.rms_px) and q.rms_px > 1.0:
        bad = True
        reasons.append(f"{name}: intrinsic take reprojection RMS {q.rms_px:.2f} px per "
                       f"coordinate")
    elif np.isfinite(q.rms_px) and q.rms_px > 3 * lens.sigma_px + 0.05:
        check = True
        reasons.append(f"{name}: intrinsic take RMS {q.rms_px:.3f} px is well above its corner "
                       f"noise {lens.sigma_px:.3f} px: a lens model too simple, or a bad detection")
    if np.isfinite(q.uncertainty_corner_px) and q.uncertainty_corner_px > MAX_UNCERTAINTY_PX:
        check = True
        reasons.append(f"{name}: projection uncertainty {q.uncertainty_corner_px:.2f} px at the "
                       f"image corners from its intrinsic take (views near the corners, tilted, "
                       f"reduce it)")
    if extrinsic_rms_px is not None and np.isfinite(q.rms_px) \
            and extrinsic_rms_px > 2 * q.rms_px + 0.1:
        check = True
        reasons.append(f"{name}: RMS {extrinsic_rms_px:.3f} px in the extrinsic take with its "
                       f"lens from the intrinsic take, {q.rms_px:.3f} px in that take: the lens "
                       f"does not fit these views (focus or zoom changed between the takes?)")
    return reasons, check, bad


def stage_summary(result, quality) -> StageSummary:
    """Both stages of ``result`` (with ``result.lenses``) and its ``quality``
    (:class:`calibrate.quality.QualityReport`, its per-camera figures already filled)."""
    lenses = result.lenses
    names = result.rig.names
    reasons, check, bad = [], False, False
    lens_px, lens_from = {}, {}
    for name, q in zip(names, quality.cameras, strict=True):
        lens = lenses.get(name)
        lens_from[name] = "extrinsic take" if lens is None else lens.kind
        lens_px[name] = float(q.uncertainty_corner_px)
        if lens is not None:
            r, ck, bd = lens_reasons(lens, q.rms_px)
            reasons += r
            check, bad = check or ck, bad or bd
    ho = quality.held_out
    ext_px = {}
    if ho is not None:
        for c, name in enumerate(names):
            depth = median_board_depth_m(result, c)
            ext_px[name] = ho.rms_mm / 1e3 / np.sqrt(3.0) * result.rig[c].fx / depth
    finite = {n: v for n, v in lens_px.items() if np.isfinite(v)}
    if not ext_px:
        limiting = None
        text = ("Which stage limits cannot be told: the extrinsic take has too few frames for "
                "the held-out check.")
    elif not finite:
        limiting = None
        worst = max(ext_px, key=ext_px.__getitem__)
        text = (f"The lenses come from {_sources(lenses)} and carry no uncertainty here, so which "
                f"stage limits cannot be told. The extrinsic stage: held-out triangulation "
                f"{ho.rms_mm:.3f} mm RMS, up to {ext_px[worst]:.3f} px per coordinate in "
                f"{worst} at its board distance.")
    else:
        lw, ew = max(finite, key=finite.__getitem__), max(ext_px, key=ext_px.__getitem__)
        limiting = "intrinsic" if finite[lw] > ext_px[ew] else "extrinsic"
        bound = (", an upper bound: the extrinsic views refine a lens taken as a prior"
                 if lens_from[lw] == "take" and lens_mode_of(result, lw) == "prior" else "")
        lens_text = (f"the lenses' projection uncertainty (1 sigma per coordinate, worst image "
                     f"corner) is at most {finite[lw]:.3f} px ({lw}, lens from "
                     f"{'its own take' if lens_from[lw] == 'take' else 'the extrinsic take'}"
                     f"{bound})")
        ext_text = (f"the extrinsic stage's held-out triangulation, {ho.rms_mm:.3f} mm RMS, is "
                    f"up to {ext_px[ew]:.3f} px per coordinate ({ew}, at its median board "
                    f"distance)")
        if limiting == "extrinsic":
            text = (f"The extrinsic stage limits the result: {ext_text}; {lens_text}. More or "
                    f"better-spread views in the extrinsic take would help most.")
        else:
            text = (f"The intrinsic stage limits the result: {lens_text}; {ext_text}. Better "
                    f"intrinsic takes (the board into the image corners, tilted) would help "
                    f"most.")
        missing = [n for n in names if not np.isfinite(lens_px[n])]
        if missing:
            text += f" No lens uncertainty for {', '.join(missing)} (lens from a file)."
    return StageSummary(lens_px=lens_px, lens_from=lens_from, extrinsic_px=ext_px,
                        limiting=limiting, text=text, reasons=reasons, check=check, bad=bad)


def _sources(lenses) -> str:
    return ", ".join(sorted({lens.source for lens in lenses.values()}))


def lens_mode_of(result, name: str) -> str:
    c = result.rig.names.index(name)
    cfg = result.bundle_config
    return "prior" if cfg is not None and any(k == c for k, _m, _i in cfg.intrinsics_prior) \
        else "held"


def lens_lines(result, quality) -> list[str]:
    """Lines for people: each camera's lens (where it came from, its take's figures, held or a
    prior) and which stage limits."""
    lines = []
    for cam in result.rig.cameras:
        lens = result.lenses.get(cam.name)
        if lens is None:
            lines.append(f"lens {cam.name}: solved from the extrinsic take (no lens given)")
            continue
        q = lens.quality
        figures = "" if q is None else (
            f" ({q.views} views, RMS {q.rms_px:.3f} px per coordinate, coverage {q.coverage:.0%}, "
            f"projection uncertainty {q.uncertainty_px:.3f} / {q.uncertainty_corner_px:.3f} px "
            f"centre / corner)")
        what = "intrinsic take" if lens.kind == "take" else "file"
        lines.append(f"lens {cam.name}: {what} {lens.source}{figures}: fx {cam.fx:.2f} fy "
                     f"{cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}, {lens_mode_of(result, cam.name)}")
    if quality.stages is not None:
        lines.append(quality.stages.text)
    return lines


def record_lenses(result, quality) -> None:
    """Write where each lens came from (and its take's figures) into the rig's cameras'
    ``extra`` (``calibration.yaml`` keeps it), and the limiting stage into the rig's
    ``extra['calibration']``."""
    for cam in result.rig.cameras:
        lens = result.lenses.get(cam.name)
        if lens is None:
            if result.lenses:
                cam.extra["lens"] = {"from": "extrinsic take"}
            continue
        rec = {"from": "intrinsic take" if lens.kind == "take" else "file",
               "source": lens.source, "mode": lens_mode_of(result, cam.name)}
        q = lens.quality
        if q is not None:
            rec.update(views=int(q.views), rms_px=round(float(q.rms_px), 6),
                       coverage=round(float(q.coverage), 4))
            if np.isfinite(q.uncertainty_corner_px):
                rec["uncertainty_px"] = round(float(q.uncertainty_corner_px), 6)
        cam.extra["lens"] = rec
    if quality.stages is not None:
        result.rig.extra.setdefault("calibration", {})["limiting_stage"] = quality.stages.limiting
