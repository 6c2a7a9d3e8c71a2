"""Simulated multi-view sessions (and the T-pose photo set) of the synthetic clothed subject.

Two output formats. ``session`` (the default of ``studio sim session``) writes the recorder's
session format (docs/session-format.md, :mod:`rig.formats.session`): ``OUT/cameras/<camera>/``
streams of the sensor's raw frames (Bayer RGGB, zstd), indexed by trigger index, one host part per
camera, plus everything below except the image folders. ``images`` writes image folders::

    OUT/<camera>/<frame:06d>.png          RGB frames (8-bit, the studio's sensor and noise)
    OUT/background/<camera>/000000.png    empty-studio frames (the keying background plate)
    OUT/raw/<camera>/<frame:06d>.png      Bayer RGGB raw frames (only with ``bayer``)
    OUT/ground_truth/calibration.yaml     the true rig (studio-calibration/1)
    OUT/ground_truth/subject/             the subject folder (studio-subject/1)
    OUT/ground_truth/motion.npz           per frame pose parameters, joints, landmarks, vertices
    OUT/ground_truth/landmarks2d.npz      per frame and camera the projected landmarks + visibility
    OUT/ground_truth/masks/<camera>/<frame:06d>.png   true foreground masks (0 / 255)
    OUT/ground_truth/depth/<camera>.npz   float16 depth maps (only with ``depth``)

Camera folders hold images directly; ``background/``, ``raw/`` and ``ground_truth/`` hold
folders, so tools that take "the sub-folders that hold images" as cameras skip them.
Frame names are the trigger indices. The same seed gives the same bytes for any worker count.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError
from rig.fileio import atomic_dir
from rig.sim.studio_scene import StudioSceneConfig
from rig.sim.subject.subject import SimSubjectConfig
from rig.workers import process_pool

TRUTH_README = """# Ground truth of a simulated session

Conventions (docs/conventions.md): metres, radians; `X_cam = R_cam_world @ X_world + t_cam_world`;
pixel centres at integer coordinates (OpenCV). World frame `simulation`: z up, floor at z = 0,
origin at the centre of the capture volume. F frames, C cameras (calibration order), J = 23
joints, M = 21 landmarks (OpenPose order, docs/conventions.md), N template vertices.

- `calibration.yaml`: the true rig (`rig.formats.studio.read_calibration`).
- `subject/`: the subject folder (docs/subject-format.md): template, skeleton, skinning,
  embedded graph, rigidity. Its frame is the rest pose; posing it with `motion.npz` through the
  skeleton (docs/skeleton.md) and dual-quaternion skinning reproduces the vertices up to the
  skirt's secondary motion, which is in `garment_offsets`.
- `motion.npz` (`rig.formats.arrays.read_npz`, or `numpy.load(path, allow_pickle=False)`):
  `frames` (F,) trigger indices; `fps` (); `theta` (F, 27); `root_rotation` (F, 3) Euler
  (R = Rz Ry Rx); `root_translation` (F, 3); `joints` (F, J, 3); `landmarks` (F, M, 3);
  `vertices` (F, N, 3) float32; `garment_offsets` (F, N, 3) float32, world frame.
- `landmarks2d.npz`: `cameras` (C,), `frames` (F,), `uv` (F, C, M, 2) projections of the 3D
  landmarks through each true camera (with distortion), `visible` (F, C, M) bool: inside the
  image and not occluded by another body part (depth test against the rendered subject, with
  each landmark's own depth below the body surface plus 2 cm as tolerance).
- `masks/<camera>/<frame:06d>.png`: 255 where the ray through the pixel centre hits the subject
  at the frame's exposure midpoint.
- `depth/<camera>.npz` (with --depth): `depth` (F, H, W) float16 camera z in metres (inf off
  the subject).
"""


@dataclass
class SimSessionConfig:
    """What a simulated session renders."""

    n_cameras: int = 14
    n_frames: int = 100
    motion: str = "walk"
    """A motion name of rig.sim.subject.motions (or 'random')."""
    fps: float = 50.0
    image_size: tuple[int, int] = (1024, 1024)
    subject: SimSubjectConfig = field(default_factory=SimSubjectConfig)
    scene: StudioSceneConfig = field(default_factory=StudioSceneConfig)
    motion_blur: bool = False
    """Average sub-frame renders (slower)."""
    bayer: bool = False
    """Also write the Bayer RGGB raw frames."""
    depth: bool = False
    """Also write depth maps."""
    background_frames: int = 1
    """Empty-studio frames per camera."""
    graph_nodes: int = 500
    """Embedded-graph nodes of the subject folder."""
    tpose_set: bool = False
    """A T-pose photo set for template reconstruction (one frame, no motion blur)."""
    output_format: str = "images"
    """``images`` (PNG folders) or ``session`` (the recorder's session format)."""


@dataclass
class SessionSummary:
    out_dir: Path
    cameras: list[str]
    n_frames: int
    n_vertices: int
    elapsed_s: float
    render_s: float

    def __str__(self) -> str:
        return (f"{len(self.cameras)} cameras x {self.n_frames} frames, subject with "
                f"{self.n_vertices} vertices; rendered in {self.render_s:.0f} s "
                f"({self.elapsed_s:.0f} s in all)")


def _obj_uv(uv_rows_down: np.ndarray) -> np.ndarray:
    """The simulator's uv (v counted from the texture's first row) -> OBJ / GL uv (v up)."""
    out = np.asarray(uv_rows_down, dtype=np.float64).copy()
    out[:, 1] = 1.0 - out[:, 1]
    return out


def _noise_rng(seed: int, frame: int, camera: int, stream: int = 7) -> np.random.Generator:
    """The sensor-noise generator of one image, keyed by (seed, stream, frame, camera)."""
    return np.random.default_rng(np.random.SeedSequence([seed, stream, frame, camera]))


@dataclass
class _CameraJob:
    index: int
    camera: Camera
    frames: np.ndarray
    vertices: np.ndarray  # (F, U, 3) split at uv seams
    faces_uv: np.ndarray
    uv: np.ndarray
    texture: np.ndarray
    landmarks: np.ndarray  # (F, M, 3)
    landmark_depth_m: np.ndarray  # (F, M) distance of each landmark to the closest surface point
    scene: StudioSceneConfig
    seed: int
    out: Path
    bayer: bool
    depth: bool
    background_frames: int
    motion_blur: bool
    output_format: str
    rig_cameras: list
    fps: float


def _visible(cam, points: np.ndarray, uv: np.ndarray, depth: np.ndarray,
             tolerance_m: np.ndarray) -> np.ndarray:
    """(M,) bool: in the image, in front, and no surface closer than the landmark's own depth
    below the body surface (plus a margin): occluded only by other body parts."""
    from rig.geometry.projection import world_to_camera

    z = world_to_camera(points, cam)[:, 2]
    with np.errstate(invalid="ignore"):
        ij = np.rint(uv)
        inside = (z > 0) & np.all(np.isfinite(uv), axis=-1) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) \
            & (ij[:, 0] < cam.width) & (ij[:, 1] < cam.height)
    out = np.zeros(len(points), dtype=bool)
    iu, iv = ij[inside, 0].astype(int), ij[inside, 1].astype(int)
    out[inside] = depth[iv, iu] >= z[inside] - tolerance_m[inside]
    return out


def landmark_surface_depth(landmarks: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(F, M) distance from each landmark to the nearest posed vertex, metres."""
    from scipy.spatial import cKDTree

    out = np.zeros(landmarks.shape[:2])
    for f in range(landmarks.shape[0]):
        out[f] = cKDTree(vertices[f]).query(landmarks[f])[0]
    return out


def _render_camera(job: _CameraJob):
    from rig.render import Mesh, Renderer, landmark_visibility
    from rig.sim.studio_scene import render_empty_studio, render_studio_frame

    cam = job.camera
    w, h = cam.image_size
    name = cam.name
    writer = None
    if job.output_format == "session":
        from rig.formats.session import CameraInfo, SessionWriter

        raw = job.scene.sensor == "bayer_rggb"
        info = CameraInfo(name, (w, h), "BayerRG8" if raw else "RGB8", serial=cam.serial,
                          driver="simulated")
        writer = SessionWriter(job.out, [info], host=f"sim-{name}", compress="zstd",
                               rig_cameras=job.rig_cameras, frame_rate_hz=job.fps,
                               calibration=job.out / "ground_truth" / "calibration.yaml",
                               take="simulated", subject="sim")
    else:
        (job.out / name).mkdir(parents=True, exist_ok=True)
    (job.out / "ground_truth" / "masks" / name).mkdir(parents=True, exist_ok=True)
    if job.bayer:
        (job.out / "raw" / name).mkdir(parents=True, exist_ok=True)
    uvs = np.zeros((len(job.frames), job.landmarks.shape[1], 2))
    vis = np.zeros((len(job.frames), job.landmarks.shape[1]), dtype=bool)
    depths = np.zeros((len(job.frames), h, w), dtype=np.float16) if job.depth else None
    scene = job.scene
    if job.motion_blur and scene.motion_blur_subframes == 1:
        from dataclasses import replace

        scene = replace(scene, motion_blur_subframes=4)
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    with Renderer(w, h) as renderer:
        for b in range(job.background_frames):
            bg = render_empty_studio(renderer, cam, scene, _noise_rng(job.seed, b, job.index, stream=8))
            d = job.out / "background" / name
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"{b:06d}.png"), cv2.cvtColor(bg.rgb, cv2.COLOR_RGB2BGR), png)
        for k, f in enumerate(job.frames):
            mesh = Mesh(job.vertices[k], job.faces_uv, uv=job.uv, texture=job.texture)
            prev = job.vertices[k - 1] if (job.motion_blur and k > 0) else None
            fr = render_studio_frame(renderer, cam, mesh, scene, _noise_rng(job.seed, int(f), job.index),
                                     previous_vertices=prev)
            stem = f"{int(f):06d}.png"
            if writer is not None:
                t_ns = int(round(int(f) * 1e9 / job.fps))
                writer.write(name, int(f), fr.bayer if fr.bayer is not None else fr.rgb,
                             device_frame_id=int(f) + 1, device_timestamp_ns=t_ns, host_ns=t_ns)
            else:
                cv2.imwrite(str(job.out / name / stem), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR), png)
            cv2.imwrite(str(job.out / "ground_truth" / "masks" / name / stem),
                        fr.mask.astype(np.uint8) * 255, png)
            if job.bayer and fr.bayer is not None and writer is None:
                cv2.imwrite(str(job.out / "raw" / name / stem), fr.bayer, png)
            # joint landmarks lie inside the body: allow each its depth below the surface
            uv, _ = landmark_visibility(cam, job.landmarks[k], fr.depth, tolerance_m=0.0)
            uvs[k], vis[k] = uv, _visible(cam, job.landmarks[k], uv, fr.depth,
                                          job.landmark_depth_m[k] + 0.02)
            if depths is not None:
                depths[k] = np.minimum(fr.depth, 65000).astype(np.float16)
    if writer is not None:
        writer.close()
    if depths is not None:
        d = job.out / "ground_truth" / "depth"
        d.mkdir(parents=True, exist_ok=True)
        np.savez(d / f"{name}.npz", depth=depths)
    return job.index, uvs, vis


def build_subject_folder_data(sim_subject, name: str = "sim", graph_nodes: int = 500):
    """A :class:`rig.formats.subject.Subject` of a simulated subject (graph, rigidity built)."""
    from rig.formats.subject import Subject
    from rig.mesh.graph import (
        EmbeddedGraphConfig,
        attach_landmarks,
        build_embedded_graph,
        node_skin_weights,
    )
    from rig.mesh.rigidity import RigidityTable, edge_weights, node_rigidity

    s = sim_subject
    graph = build_embedded_graph(s.vertices_rest, s.faces, EmbeddedGraphConfig(n_nodes=graph_nodes))
    table = RigidityTable(tuple(s.label_names), tuple(float(r) for r in s.label_rigidity))
    rig_v = np.asarray(s.vertex_rigidity, dtype=np.float64)
    return Subject(
        name=name, vertices=s.vertices_rest, faces=s.faces, uv=_obj_uv(s.uv), face_uv=s.faces_uv,
        texture=s.texture, skeleton=s.skeleton, skin_weights=s.skin_weights.astype(np.float32),
        node_skin_weights=node_skin_weights(graph, s.skin_weights).astype(np.float32),
        graph=graph, landmark_node=attach_landmarks(graph, s.skeleton.rest_landmarks()),
        rigidity_table=table, vertex_labels=np.asarray(s.labels, dtype=np.int64),
        vertex_rigidity=rig_v, node_rigidity=node_rigidity(graph, rig_v),
        edge_weights=edge_weights(graph, rig_v), source="simulated")


def simulate_session(out_dir: str | Path, config: SimSessionConfig | None = None, *, seed: int = 0,
                     workers: int | None = None, overwrite: bool = False,
                     progress: bool = True, rig=None) -> SessionSummary:
    """Render a session (or, with ``tpose_set``, the T-pose photo set) with its truth.

    ``rig``: the studio to render with (a ``rig.rig.Rig``, e.g. the truth of ``studio sim rig``
    or ``studio sim calibration``, so that one calibration serves every take); its cameras are
    scaled to ``config.image_size``. Default: a ring of ``config.n_cameras`` drawn from the seed.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.formats.studio import write_calibration
    from rig.formats.subject import write_subject
    from rig.sim.subject.motions import make_motion, motion_names
    from rig.sim.subject.subject import make_subject

    cfg = config or SimSessionConfig()
    if cfg.motion not in motion_names():
        raise ConfigError(f"unknown motion {cfg.motion!r}; choose one of {', '.join(motion_names())}")
    if cfg.output_format not in ("images", "session"):
        raise ConfigError(f"output format must be 'images' or 'session', got {cfg.output_format!r}")
    if cfg.n_frames < 1 or cfg.n_cameras < 2:
        raise ConfigError("a session needs at least 1 frame and 2 cameras")
    t0 = time.perf_counter()
    ss = np.random.SeedSequence(seed)
    rig_ss, subject_ss, motion_ss = ss.spawn(3)
    if rig is None:
        rig = make_studio_rig(StudioRigConfig(n_cameras=cfg.n_cameras, image_size=cfg.image_size,
                                              frame_rate_hz=cfg.fps),
                              rng=np.random.default_rng(rig_ss))
    else:
        from rig.rig import Rig

        scaled = [c if tuple(c.image_size) == tuple(cfg.image_size) else
                  c.scaled(cfg.image_size[0] / c.image_size[0], cfg.image_size[1] / c.image_size[1])
                  for c in rig.cameras]
        rig = Rig(scaled, trigger=rig.trigger, world=rig.world, extra=dict(rig.extra))
    subject = make_subject(cfg.subject, rng=np.random.default_rng(subject_ss))
    motion = make_motion("tpose" if cfg.tpose_set else cfg.motion, subject.skeleton,
                         n_frames=cfg.n_frames, fps=cfg.fps, rng=np.random.default_rng(motion_ss))
    seq = subject.pose_sequence(motion)
    F = seq.vertices_world.shape[0]
    frames = np.arange(F)
    uv_vertex = np.asarray(subject.uv_vertex)
    split = seq.vertices_world[:, uv_vertex]  # (F, U, 3)
    uv = _obj_uv(subject.uv)
    out_dir = Path(out_dir)
    n_workers = max(1, min(workers or os.cpu_count() or 1, len(rig)))
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        gt = tmp / "ground_truth"
        gt.mkdir()
        write_calibration(rig, gt / "calibration.yaml")
        write_subject(build_subject_folder_data(subject, graph_nodes=cfg.graph_nodes), gt / "subject")
        np.savez(gt / "motion.npz", frames=frames, fps=np.float64(cfg.fps), theta=seq.theta,
                 root_rotation=seq.root_rotation, root_translation=seq.root_translation,
                 joints=seq.joints_world, landmarks=seq.landmarks_world,
                 vertices=seq.vertices_world.astype(np.float32),
                 garment_offsets=seq.garment_offsets_m.astype(np.float32))
        (gt / "README.md").write_text(TRUTH_README, encoding="utf-8")
        lm_depth = landmark_surface_depth(seq.landmarks_world, seq.vertices_world)
        jobs = [_CameraJob(i, cam, frames, split, subject.faces_uv, uv, subject.texture,
                           seq.landmarks_world, lm_depth, cfg.scene, seed, tmp, cfg.bayer, cfg.depth,
                           cfg.background_frames, cfg.motion_blur and not cfg.tpose_set,
                           cfg.output_format, rig.names, cfg.fps)
                for i, cam in enumerate(rig.cameras)]
        M = seq.landmarks_world.shape[1]
        uv2d = np.zeros((F, len(rig), M, 2))
        vis2d = np.zeros((F, len(rig), M), dtype=bool)
        t_render = time.perf_counter()
        with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), disable=not progress, transient=True) as bar:
            task = bar.add_task(f"rendering {len(rig)} cameras x {F} frames", total=len(jobs))
            if n_workers == 1:
                results = []
                for j in jobs:
                    results.append(_render_camera(j))
                    bar.advance(task)
            else:
                import multiprocessing as mp

                with process_pool(n_workers, mp.get_context("spawn")) as pool:  # die with us
                    results = []
                    for r in pool.map(_render_camera, jobs):
                        results.append(r)
                        bar.advance(task)
        render_s = time.perf_counter() - t_render
        for i, u, v in results:
            uv2d[:, i], vis2d[:, i] = u, v
        np.savez(gt / "landmarks2d.npz", cameras=np.array(rig.names), frames=frames, uv=uv2d,
                 visible=vis2d)
    return SessionSummary(out_dir=out_dir, cameras=rig.names, n_frames=F,
                          n_vertices=len(subject.vertices_rest),
                          elapsed_s=time.perf_counter() - t0, render_s=render_s)
