"""Renderer benchmark: time per camera-frame of the simulated studio.

Measures, for a ~7k-vertex capsule person stand-in at 1024 x 1024 in the simulated 14-camera
rig: the one-time costs (GL context, per-camera lens maps), an unlit ``render_mesh``, the
full studio frame (shadow maps, lighting, spill, vignetting, Bayer noise, tone curve),
supersampled and motion-blurred variants, and a reference measured in the same run: the
``cv2.fillConvexPoly``-per-triangle rasteriser of the same mesh (mask only; docs/implementation-notes.md
Sec. 3: about 48 ms for 11k triangles at 1024 px). Projects a 100-frame session. Writes JSON and prints a
table; asserts nothing about time.

    .venv/bin/python -m bench.bench_render [--size 1024] [--cameras 14] [--frames 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import trimesh

from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.fileio import atomic_write_text
from rig.geometry.projection import project
from rig.render import Mesh, Renderer
from rig.sim.studio_scene import StudioSceneConfig, render_empty_studio, render_studio_frame

SESSION_FRAMES = 100


def person_mesh(target_vertices: int = 7000) -> Mesh:
    """A subdivided capsule standing on the floor, ~``target_vertices`` vertices, coloured."""
    n = max(8, int(round(np.sqrt(target_vertices / 4.0))))
    body = trimesh.creation.capsule(height=1.25, radius=0.2, count=[n, n]).subdivide()
    body.apply_translation([0.0, 0.0, 0.85])
    v = body.vertices
    colours = np.where((v[:, 2] > 1.0)[:, None], [0.45, 0.25, 0.2], [0.15, 0.18, 0.35])
    return Mesh(v, body.faces, vertex_colors=colours)


def fillpoly_mask(camera, mesh: Mesh) -> np.ndarray:
    """The peer reference: project, then ``cv2.fillConvexPoly`` per triangle (4 fractional
    bits), at the camera's resolution."""
    w, h = camera.image_size
    img = np.zeros((h, w), np.uint8)
    pts = np.round(project(mesh.vertices, camera) * 16).astype(np.int32)
    for tri in pts[mesh.faces]:
        cv2.fillConvexPoly(img, tri, 1, shift=4)
    return img


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall, CPU) seconds of one call; CPU time counts every thread (llvmpipe's too)."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def _stats(samples: list[tuple[float, float]]) -> dict:
    a = np.asarray(samples)
    return {"median_s": float(np.median(a[:, 0])), "mean_s": float(a[:, 0].mean()),
            "min_s": float(a[:, 0].min()), "cpu_median_s": float(np.median(a[:, 1])),
            "n": int(len(a))}


def run(size: int = 1024, n_cameras: int = 14, frames: int = 3, repeat: int = 3,
        seed: int = 0) -> dict:
    """Run every measurement; returns the results dictionary (also what the JSON holds)."""
    rng = np.random.default_rng(seed)
    rig = make_studio_rig(StudioRigConfig(n_cameras=n_cameras, image_size=(size, size)), rng=rng)
    mesh = person_mesh()
    cfg = StudioSceneConfig()
    res: dict = {"image_size": [size, size], "cameras": n_cameras,
                 "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
                 "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                             "load_average_start": list(os.getloadavg())}}

    t0 = time.perf_counter()
    renderer = Renderer(size, size, supersample=1)
    res["context_s"] = time.perf_counter() - t0
    res["machine"]["gl_renderer"] = renderer.ctx.info["GL_RENDERER"]
    res["lens_map_per_camera"] = _stats([_timed(lambda c=c: renderer.view(c)) for c in rig])

    # the peer reference and the unlit renderer on the same mesh and cameras
    cams = list(rig)
    res["fillconvexpoly_reference"] = _stats(
        [_timed(lambda c=c: fillpoly_mask(c, mesh)) for _ in range(repeat) for c in cams])
    renderer.render_mesh(cams[0], mesh.vertices, mesh.faces)  # compile the program
    res["render_mesh_unlit"] = _stats(
        [_timed(lambda c=c: renderer.render_mesh(c, mesh.vertices, mesh.faces,
                                                 vertex_colors=mesh.vertex_colors))
         for _ in range(repeat) for c in cams])

    # the studio session: frames x cameras, the subject moving (shadow maps once per frame)
    render_studio_frame(renderer, cams[0], mesh, cfg, np.random.default_rng(0))  # warm-up
    times = []
    for f in range(frames):
        moved = Mesh(mesh.vertices + [0.01 * f, 0.0, 0.0], mesh.faces,
                     vertex_colors=mesh.vertex_colors)
        for c in cams:
            times.append(_timed(lambda c=c, m=moved, f=f: render_studio_frame(
                renderer, c, m, cfg, np.random.default_rng(f))))
    res["studio_frame"] = _stats(times)
    blur = StudioSceneConfig(motion_blur_subframes=3)
    prev = mesh.vertices - [0.02, 0.0, 0.0]
    res["studio_frame_motion_blur_3"] = _stats(
        [_timed(lambda c=c: render_studio_frame(renderer, c, mesh, blur, np.random.default_rng(0),
                                                previous_vertices=prev)) for c in cams[:4]])
    res["empty_studio"] = _stats(
        [_timed(lambda c=c: render_empty_studio(renderer, c, cfg, np.random.default_rng(0)))
         for c in cams[:4]])
    renderer.release()

    with Renderer(size, size, supersample=2) as r2:
        for c in cams[:2]:
            r2.view(c)
        r2.render_mesh(cams[0], mesh.vertices, mesh.faces)
        res["render_mesh_unlit_supersample2"] = _stats(
            [_timed(lambda c=c: r2.render_mesh(c, mesh.vertices, mesh.faces))
             for _ in range(repeat) for c in cams[:2]])
        render_studio_frame(r2, cams[0], mesh, cfg, np.random.default_rng(0))
        res["studio_frame_supersample2"] = _stats(
            [_timed(lambda c=c: render_studio_frame(r2, c, mesh, cfg, np.random.default_rng(0)))
             for c in cams[:2]])

    per = res["studio_frame"]["mean_s"]
    ref = res["fillconvexpoly_reference"]["median_s"]
    res["renders_per_second"] = {"studio_frame": 1.0 / per,
                                 "render_mesh_unlit": 1.0 / res["render_mesh_unlit"]["median_s"]}
    res["ratio_to_fillconvexpoly"] = {
        "render_mesh_unlit": res["render_mesh_unlit"]["median_s"] / ref,
        "studio_frame": res["studio_frame"]["median_s"] / ref}
    res["projected_session_s"] = {
        "frames": SESSION_FRAMES, "cameras": n_cameras,
        "lens_maps_once": res["lens_map_per_camera"]["mean_s"] * n_cameras,
        "renders": per * SESSION_FRAMES * n_cameras,
        "total": res["lens_map_per_camera"]["mean_s"] * n_cameras + per * SESSION_FRAMES
        * n_cameras}
    # throughput with one worker process per core is bound by CPU time (llvmpipe's threads
    # included), which other load on a shared machine inflates far less than wall time
    cpus = os.cpu_count() or 1
    cpu_total = (res["lens_map_per_camera"]["cpu_median_s"] * n_cameras
                 + res["studio_frame"]["cpu_median_s"] * SESSION_FRAMES * n_cameras)
    res["projected_session_s"]["cpu_bound_total_all_cores"] = cpu_total / cpus
    res["machine"]["load_average_end"] = list(os.getloadavg())
    return res


def print_table(res: dict) -> None:
    w, h = res["image_size"]
    print(f"renderer benchmark: {w}x{h}, {res['cameras']} cameras, mesh "
          f"{res['mesh']['vertices']} vertices / {res['mesh']['faces']} faces, "
          f"{res['machine']['gl_renderer']}, {res['machine']['cpus']} CPUs, load "
          f"{res['machine']['load_average_start'][0]:.1f} -> "
          f"{res['machine']['load_average_end'][0]:.1f}")
    rows = [("GL context (once)", res["context_s"], None, None),
            ("lens map per camera (once)", res["lens_map_per_camera"]["mean_s"],
             res["lens_map_per_camera"]["cpu_median_s"], None)]
    for key, label in [("fillconvexpoly_reference", "fillConvexPoly per triangle (reference)"),
                       ("render_mesh_unlit", "render_mesh, unlit"),
                       ("render_mesh_unlit_supersample2", "render_mesh, unlit, supersample 2"),
                       ("studio_frame", "studio frame (shadows, spill, Bayer noise)"),
                       ("studio_frame_supersample2", "studio frame, supersample 2"),
                       ("studio_frame_motion_blur_3", "studio frame, motion blur 3 sub-frames"),
                       ("empty_studio", "empty studio frame")]:
        ref = res["fillconvexpoly_reference"]["median_s"]
        rows.append((label, res[key]["median_s"], res[key]["cpu_median_s"],
                     res[key]["median_s"] / ref))
    print(f"{'measurement':48s} {'median ms':>10s} {'CPU ms':>8s} {'x reference':>12s}")
    for label, sec, cpu, ratio in rows:
        c = "" if cpu is None else f"{cpu * 1e3:8.1f}"
        r = "" if ratio is None else f"{ratio:12.2f}"
        print(f"{label:48s} {sec * 1e3:10.1f} {c:>8s} {r}")
    p = res["projected_session_s"]
    print(f"studio renders per second: {res['renders_per_second']['studio_frame']:.1f}")
    print(f"projected {p['frames']} frames x {p['cameras']} cameras: {p['total']:.0f} s "
          f"({p['lens_maps_once']:.0f} s lens maps once + {p['renders']:.0f} s renders; "
          "PNG writing not included)")
    print(f"CPU-bound with one worker per core ({res['machine']['cpus']} cores): "
          f"{p['cpu_bound_total_all_cores']:.0f} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024, help="image width = height, pixels")
    ap.add_argument("--cameras", type=int, default=14, help="cameras in the ring")
    ap.add_argument("--frames", type=int, default=3, help="studio frames per camera timed")
    ap.add_argument("--repeat", type=int, default=3, help="repeats of the unlit timings")
    ap.add_argument("--out", type=Path, default=Path("bench/results/render.json"),
                    help="JSON output file")
    args = ap.parse_args(argv)
    res = run(args.size, args.cameras, args.frames, args.repeat)
    res["summary"] = {
        "render: studio frame ms (1024 px)": round(res["studio_frame"]["median_s"] * 1e3, 1),
        "render: x fillConvexPoly mask": round(res["ratio_to_fillconvexpoly"]["studio_frame"],
                                               2),
    }
    atomic_write_text(args.out, json.dumps(res, indent=2) + "\n")
    print_table(res)
    print(f"wrote {args.out}")
    return 0


def bench(out_dir: Path | str, quick: bool = False) -> int:
    """``make bench``'s entry (bench/run_all.py): writes OUT_DIR/render.json."""
    return main(["--out", str(Path(out_dir) / "render.json"),
                 *(["--frames", "1", "--repeat", "1"] if quick else [])])


if __name__ == "__main__":
    raise SystemExit(main())
