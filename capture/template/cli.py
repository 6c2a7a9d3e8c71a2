"""``studio template``: from T-pose photos to a rigged subject folder (the character builder).

:func:`build_template` is the library entry point (used by the command, the tests and the
benchmark); :func:`template` is the thin command. Steps (docs/character-builder.md):

0. without ``--masks`` / ``--keypoints``: the photos keyed and their keypoints detected by the
   suite's own stages (:mod:`capture.template.inputs`), never the simulator's truth;
1. photos, masks, calibration (:mod:`capture.template.reconstruct`), input checks;
2. 3-D keypoints (triangulated) and the T-pose check (:mod:`capture.template.character`);
3. visual hull (:mod:`capture.template.hull`), its re-projection checked against every mask;
4. sparse COLMAP points with the rig's poses fixed (:func:`~capture.template.reconstruct.
   sparse_points`);
5. refinement (:mod:`capture.template.surface_refinement`): limbs, hems, photo-consistency,
   sparse points;
6. remeshing to the target vertex count and texture (:mod:`capture.template.cleanup`);
7. skeleton, skinning, embedded graph, rigidity; the subject folder; the report picture.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from capture.template.hull import HullConfig
from capture.template.inputs import prepare_inputs
from capture.template.reconstruct import SparseConfig
from capture.template.surface_refinement import RefineConfig
from rig.errors import ConfigError, FileFormatError, StudioError
from rig.formats.images import read_image
from rig.names import check_plain_name

MIN_MASK_IOU = 0.85
"""A camera whose mask overlaps the hull's re-projection less than this disagrees with the
others (the hull can only be smaller than a mask; 0.85 leaves room for keying noise)."""


@dataclass
class TemplateConfig:
    """How :func:`build_template` builds a subject."""

    n_vertices: int = 6000
    """Target vertex count of the template (the result is within a few per cent)."""
    graph_nodes: int = 500
    """Target node count K of the embedded graph."""
    texture_px: int = 1024
    """Width and height of the texture image."""
    name: str = "subject"
    """Subject name written to subject.yaml."""
    use_colmap: bool = True
    """Triangulate sparse SIFT points with COLMAP and use them in the refinement."""
    fit_remeshed: bool = True
    """Let the remeshed template straddle the refined surface (``cleanup.fit_to_surface``)
    instead of having every vertex on it (chords inside: 0.2 mm of the mean Chamfer)."""
    check_pose: bool = True
    """Refuse photos that do not show a T-pose."""
    report: bool = True
    """Render the report picture into the subject folder."""
    hull: HullConfig = field(default_factory=HullConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    sparse: SparseConfig = field(default_factory=SparseConfig)


@dataclass
class BuildReport:
    """What :func:`build_template` did (also written to ``SUBJECT/build.yaml``)."""

    subject_dir: Path
    n_vertices: int
    n_nodes: int
    timings_s: dict[str, float]
    """Wall time of every step."""
    silhouette_iou: dict[str, float]
    n_sparse_points: int
    refine: dict
    remesh_method: str
    texture_coverage: float
    labels_source: str
    cpu_timings_s: dict[str, float] = field(default_factory=dict)
    """CPU time of every step (all threads of this process)."""
    masks: str = ""
    """The masks folder used (``studio template`` makes one in ``SUBJECT_inputs/``)."""
    keypoints: str = ""
    """The keypoints file used (``studio template`` makes one in ``SUBJECT_inputs/``)."""

    @property
    def total_s(self) -> float:
        return float(sum(self.timings_s.values()))


def _labels(labels: Path | None, vertices: np.ndarray, faces: np.ndarray, photos, frame: int):
    """``(vertex_labels (N,), RigidityTable, description)`` from the ``--labels`` argument."""
    from capture.template.character import labels_from_images, transfer_labels
    from rig.mesh.rigidity import RigidityTable

    if labels is None:
        table = RigidityTable.default()
        return np.full(len(vertices), table.index("skin"), np.int64), table, "none (all skin)"
    labels = Path(labels)
    if (labels / "subject.yaml").is_file():
        from rig.formats.subject import read_subject

        src = read_subject(labels, skeleton_as="dict")
        lab = transfer_labels(vertices, src.vertices, src.vertex_labels)
        return lab.astype(np.int64), src.rigidity_table, f"nearest point of {labels}"
    if labels.suffix == ".npz":
        from rig.formats.arrays import ArraySpec, read_npz

        d = read_npz(labels, {"points": ArraySpec((None, 3), kind="f"),
                              "labels": ArraySpec((None,), kind="iu"),
                              "names": ArraySpec((None,), kind="US")},
                     {"rigidity": ArraySpec((None,), kind="fiu")},
                     expected="painted clothing labels: points (P, 3), labels (P,), names (L,), "
                              "optional rigidity (L,)")
        names = tuple(str(n) for n in d["names"])
        rig_vals = d.get("rigidity")
        table = (RigidityTable(names, tuple(float(r) for r in rig_vals)) if rig_vals is not None
                 else _default_table(names))
        lab = transfer_labels(vertices, d["points"], d["labels"])
        return lab.astype(np.int64), table, f"painted points {labels}"
    if labels.is_dir():

        from rig.formats.yamlio import load_yaml

        meta = labels / "labels.yaml"
        if not meta.is_file():
            raise FileFormatError(meta, "a label-image folder needs labels.yaml "
                                        "(labels: [{name, rigidity}, ...])")
        entries = load_yaml(meta).get("labels", [])
        table = RigidityTable(tuple(str(e["name"]) for e in entries),
                              tuple(float(e["rigidity"]) for e in entries))
        from capture.template.reconstruct import _find_image

        images = []
        for cam in photos.cameras:
            p = _find_image(labels, cam.name, frame)
            if p is None:
                raise FileFormatError(labels / cam.name, "no label image", camera=cam.name)
            img = read_image(p, camera=cam.name)
            if img.ndim != 2:
                raise FileFormatError(p, "expected a single-channel image of label indices",
                                      camera=cam.name)
            images.append(img.astype(np.int64))
        lab = labels_from_images(vertices, faces, photos.cameras, images, len(table.names))
        return lab, table, f"label images {labels}"
    raise ConfigError(f"--labels {labels}: expected a subject folder, a .npz of painted points "
                      "or a folder of label images")


def _default_table(names: tuple[str, ...]):
    from rig.mesh.rigidity import DEFAULT_RIGIDITY, RigidityTable

    return RigidityTable(names, tuple(DEFAULT_RIGIDITY.get(n, 200.0) for n in names))


def build_template(tpose_dir: str | Path, calibration: str | Path, out_dir: str | Path, *,
                   masks_dir: str | Path, keypoints: str | Path,
                   labels: str | Path | None = None, config: TemplateConfig | None = None,
                   overwrite: bool = False, frame: int = 0, log=None) -> BuildReport:
    """Build a rigged subject folder from a T-pose photo set.

    Args:
        tpose_dir: ``<camera>/<frame:06d>.png`` photos (a ``studio sim tpose`` folder works).
        calibration: ``calibration.yaml`` of the rig.
        out_dir: the subject folder to write.
        masks_dir: foreground masks, same layout (``studio key``;
            :func:`capture.template.inputs.prepare_inputs` makes them).
        keypoints: ``keypoints.npz`` (``studio keypoints``; ``prepare_inputs`` makes it).
        labels: clothing labels: a subject folder, painted points (.npz) or label images.
        log: optional ``callable(str)`` for progress lines.
    Raises:
        StudioError: bad input, with the camera and the problem named.
    """
    from capture.template import (
        character,
        cleanup,
        hull,
        photo_consistency,
        reconstruct,
        surface_refinement,
    )
    from rig.formats.studio import read_calibration
    from rig.formats.subject import write_subject

    cfg = config or TemplateConfig()
    tpose_dir, out_dir = Path(tpose_dir), Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ConfigError(f"{out_dir} already exists (use --force to replace it)")
    masks_dir, keypoints = Path(masks_dir), Path(keypoints)
    if not keypoints.is_file():
        raise FileFormatError(keypoints, "no 2-D keypoints file (give --keypoints)")
    lap = _Laps(log)
    rig = read_calibration(calibration)
    photos = reconstruct.load_photo_set(tpose_dir, rig, masks_dir, frame=frame)
    reconstruct.check_masks(photos)
    kp = character.read_keypoints(keypoints, frame=frame)
    landmarks = character.triangulate_landmarks(rig, kp)
    if cfg.check_pose:
        character.check_tpose(landmarks)
    lap("inputs")
    hull_res = hull.visual_hull(photos.cameras, photos.masks, cfg.hull)
    checks = _check_hull(photos, hull_res, cfg)
    lap("hull")
    sparse_pts = None
    if cfg.use_colmap:
        sparse_pts = reconstruct.sparse_points(photos, cfg.sparse).points
        lap("colmap")
    stack = photo_consistency.ImageStack(photos.cameras, photos.images)
    verts, rstats = surface_refinement.refine_surface(
        hull_res.vertices, hull_res.faces, stack, sparse_pts, character.limb_axes(landmarks),
        cfg.refine, field=hull_res.field)
    lap("refine")
    v, f, method = cleanup.remesh(verts, hull_res.faces, cfg.n_vertices)
    if cfg.fit_remeshed:
        v = cleanup.fit_to_surface(v, f, verts, hull_res.faces)
    tex = cleanup.bake_texture(v, f, photos.cameras, photos.images, size_px=cfg.texture_px)
    lap("remesh+texture")
    subject, label_source = _rig_subject(cfg, landmarks, v, f, tex, labels, photos, frame)
    lap("rig")
    write_subject(subject, out_dir, overwrite=overwrite)
    report = BuildReport(
        subject_dir=out_dir, n_vertices=len(v), n_nodes=subject.graph.n_nodes,
        timings_s=lap.wall_s, silhouette_iou={c.camera: round(c.iou, 4) for c in checks},
        n_sparse_points=0 if sparse_pts is None else len(sparse_pts),
        refine={k: (round(x, 3) if isinstance(x, float) else x)
                for k, x in vars(rstats).items()},
        remesh_method=method, texture_coverage=round(tex.coverage, 4),
        labels_source=label_source, cpu_timings_s=lap.cpu_s, masks=str(masks_dir),
        keypoints=str(keypoints))
    _write_extras(out_dir, subject, tex.vertex_colors, report, photos if cfg.report else None)
    lap("write")
    return report


class _Laps:
    """Wall and CPU seconds per step of the build, each step timed from the end of the last;
    ``log`` (``callable(str)``) gets one line per step."""

    def __init__(self, log=None) -> None:
        self.say = log or (lambda _msg: None)
        self.wall_s: dict[str, float] = {}
        self.cpu_s: dict[str, float] = {}
        self._t, self._c = time.perf_counter(), time.process_time()

    def __call__(self, name: str) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        self.wall_s[name] = round(now - self._t, 3)
        self.cpu_s[name] = round(cpu - self._c, 3)
        self._t, self._c = now, cpu
        self.say(f"{name}: {self.wall_s[name]:.1f} s")


def _check_hull(photos, hull_res, cfg: TemplateConfig) -> list:
    """The hull's re-projection against every mask (:func:`capture.template.hull.
    check_silhouettes`); StudioError naming the cameras where the subject touches the image
    border, the hull is not covered by enough views, or a mask disagrees with the others."""
    from capture.template import hull

    checks = hull.check_silhouettes(photos.cameras, photos.masks, hull_res.vertices,
                                    hull_res.faces)
    cut = [c.camera for c in checks if c.border_px > 0]
    if cut:
        raise StudioError(f"the subject touches the image border in {', '.join(cut)}: part of "
                          "the body is cut off there; frame the subject fully in every camera")
    hull.check_coverage(hull_res, photos.cameras, min_views=cfg.hull.min_views)
    bad = [c for c in checks if c.iou < MIN_MASK_IOU]
    if bad:
        raise StudioError(
            "the masks disagree with each other: " + ", ".join(
                f"{c.camera} (mask vs hull overlap {c.iou:.2f})" for c in bad)
            + f" (expected >= {MIN_MASK_IOU}); check those cameras' masks, frames and calibration")
    return checks


def _rig_subject(cfg: TemplateConfig, landmarks, v: np.ndarray, f: np.ndarray, tex, labels,
                 photos, frame: int):
    """The rigged subject of the template mesh ``v (N, 3)``, ``f (T, 3)`` with its texture:
    skeleton, skinning (loose clothing by its labels), embedded graph and rigidity. Returns
    ``(Subject, where the labels came from)``."""
    from capture.template import character
    from rig.formats.subject import Subject
    from rig.mesh.graph import (
        EmbeddedGraphConfig,
        attach_landmarks,
        build_embedded_graph,
        node_skin_weights,
    )
    from rig.mesh.rigidity import edge_weights, node_rigidity, vertex_rigidity

    skeleton = character.fit_skeleton(landmarks, v, f, check_pose=False)
    vertex_labels, table, label_source = _labels(labels, v, f, photos, frame)
    loose = np.isin(vertex_labels, [i for i, n in enumerate(table.names)
                                    if any(w in n.lower() for w in character.LOOSE_WORDS)])
    weights = character.skinning_weights(skeleton, v, f, loose)
    graph = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=cfg.graph_nodes))
    s_v = vertex_rigidity(vertex_labels, table)
    subject = Subject(
        name=cfg.name, vertices=v, faces=f, uv=tex.uv, face_uv=tex.face_uv,
        texture=tex.texture, skeleton=skeleton, skin_weights=weights.astype(np.float32),
        node_skin_weights=node_skin_weights(graph, weights).astype(np.float32), graph=graph,
        landmark_node=attach_landmarks(graph, skeleton.rest_landmarks()),
        rigidity_table=table, vertex_labels=vertex_labels, vertex_rigidity=s_v,
        node_rigidity=node_rigidity(graph, s_v), edge_weights=edge_weights(graph, s_v),
        source="reconstructed",
        frame_description="subject frame: the T-pose as reconstructed in the calibration's "
                          "world frame (metres, z up, feet on the floor z = 0)")
    return subject, label_source


def _write_extras(out_dir: Path, subject, vertex_colors: np.ndarray, report: BuildReport,
                  photos) -> None:
    """``vertex_colors.npz``, ``build.yaml`` and (with photos) ``report.png`` / ``report.html``
    beside the subject files (readers of the format ignore them)."""
    from rig.fileio import atomic_path, atomic_write_text
    from rig.formats.yamlio import dump_yaml

    with atomic_path(out_dir / "vertex_colors.npz") as tmp:
        np.savez(tmp, vertex_colors=vertex_colors)
    if photos is not None:
        from capture.template.report import write_report

        write_report(out_dir, subject, vertex_colors, report)
    data = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(report).items()}
    atomic_write_text(out_dir / "build.yaml", dump_yaml(data))


# --------------------------------------------------------------------------------------- CLI
def template(
    tpose: Annotated[Path, typer.Argument(help="T-pose photo set: <camera>/000000.png (a "
                                          "`studio sim tpose` folder works), or the T-pose "
                                          "recorded: a session folder or the cameras' videos "
                                          "(see --frame).", show_default=False)],
    calibration: Annotated[Path, typer.Option("--calibration", help="calibration.yaml of the "
                                              "rig.", show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Subject folder to write.",
                                      show_default=False)],
    vertices: Annotated[int, typer.Option("--vertices", help="Template vertex count.")] = 6000,
    graph_nodes: Annotated[int, typer.Option("--graph-nodes", help="Embedded-graph nodes.")]
    = 500,
    masks: Annotated[Path | None, typer.Option("--masks", help="Foreground masks "
                                               "<camera>/000000.png from `studio key` "
                                               "(default: the photos keyed into "
                                               "OUT_inputs/masks).")] = None,
    keypoints: Annotated[Path | None, typer.Option("--keypoints", help="keypoints.npz from "
                                                   "`studio keypoints` (default: detected with "
                                                   "MediaPipe into OUT_inputs/keypoints.npz)."
                                                   )] = None,
    labels: Annotated[Path | None, typer.Option("--labels", help="Clothing labels: a subject "
                                                "folder (nearest point), painted points (.npz: "
                                                "points, labels, names[, rigidity]) or a folder "
                                                "of label images with labels.yaml.")] = None,
    name: Annotated[str, typer.Option("--name", help="Subject name.")] = "subject",
    no_colmap: Annotated[bool, typer.Option("--no-colmap", help="Skip the sparse COLMAP "
                                            "points.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing subject "
                                        "folder.")] = False,
    frame: Annotated[int | None, typer.Option("--frame", help="The T-pose's frame: the "
                                              "photos' <frame:06d>.png, a session's trigger "
                                              "index or a video's frame (default: 0 for "
                                              "photos, the first frame every camera has for "
                                              "a recording).", show_default=False)] = None,
) -> None:
    """Build a rigged subject (template, skeleton, skinning, graph, rigidity) from T-pose photos.

    Writes a studio-subject/1 folder (docs/subject-format.md) plus report.png, build.yaml and
    vertex_colors.npz; docs/character-builder.md explains every step.
    """
    from rich.console import Console

    check_plain_name(name, "--name: the subject name")  # before any work, as write_subject
    if vertices < 500:
        raise ConfigError(f"--vertices must be at least 500, got {vertices}")
    if graph_nodes < 4 or graph_nodes >= vertices:
        raise ConfigError(f"--graph-nodes must be in [4, {vertices}), got {graph_nodes}")
    console = Console(stderr=True)
    cfg = TemplateConfig(n_vertices=vertices, graph_nodes=graph_nodes, name=name,
                         use_colmap=not no_colmap)
    inputs = prepare_inputs(tpose, calibration, out, masks_dir=masks, keypoints=keypoints,
                            overwrite=force, frame=frame, log=print)
    report = build_template(inputs.photos_dir or tpose, calibration, out,
                            masks_dir=inputs.masks_dir, keypoints=inputs.keypoints,
                            labels=labels, config=cfg, overwrite=force, frame=inputs.frame,
                            log=lambda m: console.print(f"[dim]{m}[/dim]"))
    print(f"wrote {report.subject_dir}: {report.n_vertices} vertices, {report.n_nodes} graph "
          f"nodes, {report.n_sparse_points} sparse points, in {report.total_s:.0f} s")
