"""``studio infer``, ``eval``, ``export`` and ``finetune`` with a model trained on the small
simulated studio, checked against independent implementations (numpy least squares, scipy,
OpenCV, trimesh, pxr, PyAV, onnxruntime)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepcap.infer.run import InferJob, run_inference
from deepcap.infer.smoothing import gaussian_kernel, smooth_sequence
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.studio import read_calibration
from rig.formats.yamlio import load_yaml

CAMERA = "cam01"


@pytest.fixture(scope="module")
def inputs(train_session, train_keypoints, train_dataset) -> list[str]:
    return [str(train_session), "--camera", CAMERA, "--masks",
            str(train_session / "ground_truth" / "masks"), "--keypoints", str(train_keypoints),
            "--calibration", str(train_dataset / "calibration.yaml")]


@pytest.fixture(scope="module")
def result(trained, inputs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("infer") / "result"
    assert main(["infer", str(trained), *inputs, "-o", str(out), "--no-smooth",
                 "--device", "cpu"]) == 0
    return out


def test_infer_writes_every_frame_with_the_templates_topology(result, trained):
    m = load_yaml(result / "result.yaml")
    assert m["format"] == "studio-result/1" and m["camera"]["calibrated"]
    with np.load(result / "result.npz") as z:
        assert z["frames"].tolist() == list(range(6))
        n = load_yaml(trained / "model.yaml")["subject"]["n_vertices"]
        assert z["vertices"].shape == (6, n, 3) and np.isfinite(z["vertices"]).all()
        assert z["joints"].shape == (6, 23, 3) and z["theta"].shape == (6, 27)
    assert not (result / ".chunks").exists()


def test_the_translation_is_the_single_view_alignment(result, train_keypoints, train_dataset):
    """Eqs. 4-5 with the input camera's rays, solved here by numpy least squares from OpenCV's
    undistorted rays: the result's landmarks minus its translation are the rotated model
    landmarks Q, and t minimises sum sigma |(I - d d^T)(Q + t - o)|^2."""
    from rig.formats.keypoints import read_keypoints

    cam = read_calibration(train_dataset / "calibration.yaml")[CAMERA]
    kp = read_keypoints(train_keypoints)
    ci = kp.cameras.index(CAMERA)
    with np.load(result / "result.npz") as z:
        frames, L, t = z["frames"], z["landmarks"], z["translation"]
    o = cam.center_world
    for i, f in enumerate(frames):
        r = list(kp.frames).index(int(f))
        uv, sigma = kp.uv[r, ci], kp.confidence[r, ci]
        ok = (sigma >= 0.4) & np.isfinite(uv).all(-1)
        xy = cv2.undistortPoints(uv[ok].reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
        d = np.c_[xy, np.ones(len(xy))] @ cam.R_cam_world  # world directions, R^T x
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Q = L[i, ok] - t[i]
        rows, rhs = [], []
        for dm, qm, s in zip(d, Q, sigma[ok]):
            P = np.sqrt(s) * (np.eye(3) - np.outer(dm, dm))
            rows.append(P)
            rhs.append(P @ (o - qm))
        t_ls = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
        assert np.allclose(t[i], t_ls, atol=2e-4), (f, t[i], t_ls)  # float32 layers


def test_an_interrupted_run_resumes_and_equals_an_uninterrupted_one(trained, train_session,
                                                                    train_keypoints,
                                                                    train_dataset, result,
                                                                    tmp_path):
    job = InferJob(trained, train_session, tmp_path / "r", camera=CAMERA,
                   calibration=train_dataset / "calibration.yaml",
                   masks=train_session / "ground_truth" / "masks", keypoints=train_keypoints,
                   batch_size=2, smooth=False)

    def stop(done, total):
        if done == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_inference(job, stop)
    assert len(list((tmp_path / "r" / ".chunks").glob("chunk_*.npz"))) == 2
    run_inference(job)
    with np.load(tmp_path / "r" / "result.npz") as a, np.load(result / "result.npz") as b:
        for k in ("frames", "vertices", "translation", "theta"):
            assert np.allclose(a[k], b[k], atol=1e-5), k


def test_smoothing_is_scipys_gaussian_in_the_interior():
    from scipy.ndimage import gaussian_filter1d

    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 4, 3))
    frames = np.arange(20)
    got = smooth_sequence(x, frames)
    want = gaussian_filter1d(x, sigma=1.0, axis=0, truncate=2.0, mode="nearest")
    assert np.allclose(got[2:-2], want[2:-2], atol=1e-12)
    assert np.isclose(gaussian_kernel().sum(), 1.0) and len(gaussian_kernel()) == 5
    # a gap starts a new run: frames on either side do not mix
    gap = smooth_sequence(x, np.r_[np.arange(10), np.arange(20, 30)])
    assert np.allclose(gap[:10], smooth_sequence(x[:10], np.arange(10)))


def test_bad_sources_give_one_line(trained, train_session, tmp_path, capsys):
    assert main(["infer", str(trained), str(train_session), "-o", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "--camera" in err and "cam00" in err and len(err.strip().splitlines()) == 1
    assert main(["infer", str(trained), str(tmp_path / "missing.mp4"), "-o",
                 str(tmp_path / "x")]) == 2
    assert "not found" in capsys.readouterr().err


def test_eval_scores_against_the_truth_like_independent_code(result, train_session, tmp_path,
                                                           capsys):
    truth = train_session / "ground_truth"
    assert main(["eval", str(result), "--truth", str(truth), "--pose-every", "1",
                 "--iou-every", "3", "-o", str(tmp_path / "t")]) == 0
    assert "| Method | GLE (mm)" in capsys.readouterr().out
    row = json.loads((tmp_path / "t" / "metrics.json").read_text())["results"][0]
    with np.load(result / "result.npz") as z, np.load(truth / "motion.npz") as g:
        pj, gj = z["joints"], g["joints"][z["frames"]]
    assert np.isclose(row["GLE_mm"], 1e3 * np.linalg.norm(pj[:, 0] - gj[:, 0], axis=1).mean())
    # the metrics themselves against scipy's Kabsch and a brute-force loop:
    # tests/deepcap/evaluate/test_metrics.py
    # AMVIoU against OpenCV's rasteriser (which fills up to a pixel more along edges)
    cal = read_calibration(truth / "calibration.yaml")
    with np.load(result / "result.npz") as z, np.load(truth / "motion.npz") as g:
        ious = []
        for i in (0, 3):
            V = z["vertices"][i] - z["joints"][i, 0] + g["joints"][i, 0]
            for cam in cal:
                uv, _ = cv2.projectPoints(V.astype(np.float64), cv2.Rodrigues(cam.R_cam_world)[0],
                                          cam.t_cam_world, cam.K, cam.dist)
                mask = np.zeros((cam.height, cam.width), np.uint8)
                for tri in z["faces"]:
                    cv2.fillConvexPoly(mask, np.round(uv[tri, 0] * 16).astype(np.int32), 1,
                                       shift=4)
                gt = cv2.imread(str(truth / "masks" / cam.name / f"{i:06d}.png"), 0) > 127
                ious.append((mask.astype(bool) & gt).sum() / (mask.astype(bool) | gt).sum())
    assert abs(row["AMVIoU"] - 100 * np.mean(ious)) < 3.0, (row["AMVIoU"], np.mean(ious))
    assert {"SVIoU", "RVIoU"} <= set(row)


def _same_point_set(a: np.ndarray, b: np.ndarray, tol_m: float = 1e-5) -> bool:
    """Every point of ``a`` is a point of ``b`` and every point of ``b`` one of ``a``."""
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return bool(cKDTree(b).query(a)[0].max() < tol_m and cKDTree(a).query(b)[0].max() < tol_m)


def test_every_export_opens_in_another_reader(result, tmp_path):
    import av
    import trimesh
    from pxr import Usd, UsdGeom

    with np.load(result / "result.npz") as z:
        V, frames = z["vertices"], z["frames"]
    for fmt in ("obj", "ply", "gltf", "usd", "video", "onnx"):
        assert main(["export", str(result), "--to", fmt, "-o", str(tmp_path / fmt)]) == 0, fmt
    for fmt in ("obj", "ply"):
        mesh = trimesh.load(tmp_path / fmt / f"frame_000002.{fmt}", process=False,
                            force="mesh")
        if fmt == "ply":
            assert np.allclose(mesh.vertices, V[2], atol=1e-5)
        else:  # trimesh splits OBJ vertices at texture seams: every one is a result vertex
            assert _same_point_set(mesh.vertices, V[2])
    scene = trimesh.load(tmp_path / "gltf" / "result.glb")
    (geom,) = scene.geometry.values()
    assert _same_point_set(geom.vertices, V[0]) and len(geom.faces) == len(mesh.faces)
    T, _ = scene.graph[scene.graph.nodes_geometry[0]]  # glTF is y-up: the studio's z is its y
    assert np.allclose(T[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-6)
    stage = Usd.Stage.Open(str(tmp_path / "usd" / "result.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z  # a calibrated studio world
    mesh = UsdGeom.Mesh(next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)))
    attr = mesh.GetPointsAttr()
    assert attr.GetTimeSamples() == [float(f) for f in frames]
    assert np.allclose(np.array(attr.Get(3.0)), V[3], atol=1e-6)
    with av.open(str(tmp_path / "video" / "overlay.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == len(frames)
    report = load_yaml(tmp_path / "onnx" / "onnx.yaml")
    assert report["posenet"]["max_abs_difference"] < 1e-4
    assert report["defnet"]["max_abs_difference"] < 1e-4


def test_finetuning_adapts_both_networks_in_a_new_folder(trained, train_session,
                                                         train_keypoints, train_dataset,
                                                         tmp_path):
    import torch

    from deepcap.infer.finetune import FinetuneJob, FinetuneSettings, finetune
    from deepcap.networks.model import load_model

    st = FinetuneSettings(posenet_iterations=3, defnet_iterations=3, learning_rate=1e-3,
                          posenet_batch=4, defnet_batch=2)
    out = tmp_path / "ft"
    m = finetune(FinetuneJob(trained, train_session, out, st, camera=CAMERA,
                             calibration=train_dataset / "calibration.yaml",
                             masks=train_session / "ground_truth" / "masks",
                             keypoints=train_keypoints))
    assert m["finetuned"]["networks"] == ["posenet", "defnet"]
    before, after = load_model(trained), load_model(out)
    assert not torch.equal(before.posenet.head.weight, after.posenet.head.weight)
    assert not torch.equal(before.defnet.head.weight, after.defnet.head.weight)
    assert (out / "subject" / "subject.yaml").is_file()


def test_the_depth_prior_keeps_each_root_near_its_untuned_depth(trained, train_session,
                                                                train_keypoints,
                                                                train_dataset, tmp_path):
    """One view's losses leave the distance along the ray free (finetune module docstring);
    the depth prior holds each frame's root depth near the untuned model's. The same strong
    adaptation with and without it: the first loss is the same (the prior starts at 0), and
    inferred on the same frames the prior's root depths stay closer to the untuned ones."""
    import dataclasses

    from deepcap.infer.finetune import FinetuneJob, FinetuneSettings, finetune
    from rig.formats.arrays import read_npz

    cal = train_dataset / "calibration.yaml"
    masks = train_session / "ground_truth" / "masks"
    # 300 times the paper's rate: the free roots move 0.40 m, the prior's 0.065 m (measured;
    # 3e-3 diverged with torch 2.16's Adam, which finetune now refuses)
    free = FinetuneSettings(posenet_iterations=8, defnet_iterations=0, learning_rate=3e-4,
                            posenet_batch=4, defnet_batch=2, w_keypoints=1e-2, w_depth=0.0)
    first = {}
    for name, st in (("free", free), ("prior", dataclasses.replace(free, w_depth=1e4))):
        m = finetune(FinetuneJob(trained, train_session, tmp_path / name, st, camera=CAMERA,
                                 calibration=cal, masks=masks, keypoints=train_keypoints))
        assert m["finetuned"]["settings"]["w_depth"] == st.w_depth
        first[name] = m["finetuned"]["log"]["posenet"]["loss_first"]
    assert first["prior"] == pytest.approx(first["free"], rel=1e-5)
    cam = read_calibration(cal)[CAMERA]
    depth = {}
    for name, model in (("before", trained), ("free", tmp_path / "free"),
                        ("prior", tmp_path / "prior")):
        out = tmp_path / f"result_{name}"
        run_inference(InferJob(model, train_session, out, camera=CAMERA, calibration=cal,
                               masks=masks, keypoints=train_keypoints, smooth=False))
        t = read_npz(out / "result.npz", ("translation",))["translation"]  # (F, 3) world
        depth[name] = (t @ cam.R_cam_world.T + cam.t_cam_world)[:, 2]  # independent of torch
    moved = {k: float(np.abs(depth[k] - depth["before"]).mean()) for k in ("free", "prior")}
    assert moved["free"] > 1e-3, moved  # the adaptation did move the roots
    assert moved["prior"] < 0.5 * moved["free"], moved


def test_a_diverging_adaptation_writes_no_model(trained, train_session, train_keypoints,
                                                train_dataset, tmp_path, monkeypatch):
    """A loss that grows ten-thousandfold stops the adaptation with the stage, the iteration
    and the learning rate named, and no model folder is written."""
    import deepcap.infer.finetune as ft

    real, calls = ft._posenet_loss, [0]

    def growing(*args, **kw):
        calls[0] += 1
        return real(*args, **kw) * (1.0 if calls[0] < 3 else 1e5)

    monkeypatch.setattr(ft, "_posenet_loss", growing)
    st = ft.FinetuneSettings(posenet_iterations=5, defnet_iterations=0, learning_rate=1e-6,
                             posenet_batch=2, defnet_batch=2)
    out = tmp_path / "diverged"
    with pytest.raises(ConfigError, match=r"posenet, iteration 2: the loss grew .*\(diverged\)"):
        ft.finetune(ft.FinetuneJob(trained, train_session, out, st, camera=CAMERA,
                                   calibration=train_dataset / "calibration.yaml",
                                   keypoints=train_keypoints))
    assert not (out / "model.yaml").exists()


def test_a_guessed_camera_is_said_and_exported_upright(trained, train_session, train_keypoints,
                                                       train_dataset, tmp_path, capsys):
    """Without a calibration: a pinhole of the given field of view at the origin (y down,
    z forward); result.yaml says so and the glTF / USD scenes turn that frame y-up."""
    import trimesh
    from pxr import Usd, UsdGeom

    from tests.one_line import one_line_error

    args = [str(train_session), "--camera", CAMERA, "--masks",
            str(train_session / "ground_truth" / "masks"), "--keypoints", str(train_keypoints),
            "--frames", "0:2", "--no-smooth", "--device", "cpu"]
    capsys.readouterr()
    code = main(["infer", str(trained), *args, "--fov", "50", "--calibration",
                 str(train_dataset / "calibration.yaml"), "-o", str(tmp_path / "both")])
    one_line_error(capsys, code, "--fov", "--calibration")
    assert not (tmp_path / "both" / "result.yaml").exists()
    out = tmp_path / "guess"
    assert main(["infer", str(trained), *args, "--fov", "50", "-o", str(out)]) == 0
    m = load_yaml(out / "result.yaml")
    assert m["camera"]["calibrated"] is False and "50.0 degrees" in m["camera"]["note"]
    w, h = read_calibration(train_dataset / "calibration.yaml")[CAMERA].image_size
    K = np.array(m["camera"]["K"])  # fx = fy = (W / 2) / tan(fov / 2), centred
    assert abs(K[0, 0] - (w / 2) / np.tan(np.radians(25.0))) < 1e-6 * K[0, 0]
    assert np.allclose(K[:2, 2], [(w - 1) / 2, (h - 1) / 2], atol=0.51)
    assert K[0, 0] == K[1, 1]
    assert main(["export", str(out), "--to", "gltf", "-o", str(tmp_path / "g")]) == 0
    scene = trimesh.load(tmp_path / "g" / "result.glb")
    T, _ = scene.graph[scene.graph.nodes_geometry[0]]  # camera y down -> glTF y up
    assert np.allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-6)
    assert main(["export", str(out), "--to", "usd", "-o", str(tmp_path / "u")]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "u" / "result.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    M = np.array(UsdGeom.Xformable(stage.GetPrimAtPath("/capture"))
                 .ComputeLocalToWorldTransform(0.0))
    assert np.allclose(M[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-6)
