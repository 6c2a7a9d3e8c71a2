"""``studio export``: a result as files other tools open (docs/inference.md).

- ``obj`` / ``ply``: one mesh per frame, ``OUT/frame_<frame:06d>.obj|ply``; OBJ files carry the
  template's texture coordinates and share ``template.mtl`` and ``texture.png``.
- ``gltf``: one binary glTF (``OUT/result.glb``): the textured template of the first frame and
  one morph target per later frame, animated by a STEP weights track at the source's frame rate
  (glTF 2.0 morph targets; readers: Blender, three.js, trimesh).
- ``usd``: ``OUT/result.usda``, a ``UsdGeom.Mesh`` whose points are time-sampled per frame
  (time code = frame index, ``timeCodesPerSecond`` = the frame rate).
- ``video``: ``OUT/overlay.mp4``, the mesh (flat-shaded, half transparent) and the input
  keypoints drawn over the input frames.
- ``onnx``: ``OUT/posenet.onnx`` and ``OUT/defnet.onnx`` of the result's model (or of a model
  folder), each checked against PyTorch with onnxruntime (``OUT/onnx.yaml`` gives the largest
  difference).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_path, atomic_write_text
from rig.formats.arrays import read_npz
from rig.formats.obj import ObjSequence
from rig.formats.yamlio import dump_yaml, load_yaml

FORMATS = ("obj", "ply", "gltf", "usd", "video", "onnx")
DEFAULT_FPS = 25.0


def read_result(folder: Path) -> tuple[dict, dict]:
    """(manifest, arrays) of a ``studio infer`` result."""
    if not (folder / "result.yaml").is_file():
        raise ConfigError(f"{folder}: not a result of `studio infer` (no result.yaml)")
    m = load_yaml(folder / "result.yaml")
    a = read_npz(folder / "result.npz", ("frames", "vertices", "faces"),
                 ("crops", "translation", "joints", "landmarks"))
    return m, a


def _template(m: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Path]:
    """uv (U, 2), face_uv (T, 3), faces (T, 3), texture (H, W, 3) of the model's subject."""
    from rig.formats.obj import read_obj
    from rig.formats.subject import _read_texture

    folder = Path(m["model"]) / "subject"
    _, faces, uv, face_uv = read_obj(folder / "template.obj", require_uv=True)
    tex = folder / "texture.png"
    return uv, face_uv, faces, _read_texture(tex), tex


def export_meshes(m: dict, a: dict, out: Path, fmt: str) -> list[Path]:
    import shutil

    import trimesh

    out.mkdir(parents=True, exist_ok=True)
    written = []
    faces = a["faces"]
    if fmt == "obj":
        uv, face_uv, tfaces, _, tex = _template(m)
        if not np.array_equal(tfaces, faces):
            raise FileFormatError(Path(m["model"]) / "subject" / "template.obj",
                                  "its faces differ from the result's")
        shutil.copyfile(tex, out / "texture.png")
        atomic_write_text(out / "template.mtl", "newmtl template\nKd 1 1 1\nmap_Kd texture.png\n")
        # metres to the micrometre: a mesh sequence's files stay small
        seq = ObjSequence(faces, uv=uv, face_uv=face_uv, mtllib="template.mtl",
                          material="template", decimals=6)
        for f, V in zip(a["frames"], a["vertices"]):
            written.append(seq.write(out / f"frame_{int(f):06d}.obj", V))
    else:
        for f, V in zip(a["frames"], a["vertices"]):
            p = out / f"frame_{int(f):06d}.ply"
            mesh = trimesh.Trimesh(V.astype(np.float64), faces, process=False)
            with atomic_path(p) as tmp:
                mesh.export(tmp, file_type="ply")
            written.append(p)
    return written


def export_gltf(m: dict, a: dict, out: Path, fps: float) -> Path:
    """One .glb with morph targets (module docstring)."""
    import cv2
    import pygltflib as g

    uv, face_uv, tfaces, texture, _ = _template(m)
    faces = a["faces"]
    # glTF vertices carry one uv each: split the template's vertices at uv seams
    corners = np.stack([faces.reshape(-1), face_uv.reshape(-1)], 1)
    pairs, inverse = np.unique(corners, axis=0, return_inverse=True)
    idx = inverse.reshape(-1).astype(np.uint32)
    V = a["vertices"][:, pairs[:, 0]].astype(np.float32)  # (F, P, 3)
    tex_uv = uv[pairs[:, 1]].astype(np.float32).copy()
    tex_uv[:, 1] = 1.0 - tex_uv[:, 1]  # OBJ v up -> glTF v down
    ok, png = cv2.imencode(".png", texture[..., ::-1])
    blobs: list[bytes] = []
    views: list[g.BufferView] = []
    accessors: list[g.Accessor] = []

    def add(data: np.ndarray, ctype: int, atype: str, target: int | None = None,
            minmax: bool = False) -> int:
        offset = sum(len(b) for b in blobs)
        raw = np.ascontiguousarray(data).tobytes()
        blobs.append(raw + b"\0" * ((-len(raw)) % 4))
        views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(raw),
                                  target=target))
        acc = g.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(data),
                         type=atype)
        if minmax:
            acc.min = data.min(0).tolist()
            acc.max = data.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    pos = add(V[0], g.FLOAT, g.VEC3, g.ARRAY_BUFFER, True)
    texc = add(tex_uv, g.FLOAT, g.VEC2, g.ARRAY_BUFFER)
    ind = add(idx, g.UNSIGNED_INT, g.SCALAR, g.ELEMENT_ARRAY_BUFFER)
    targets = [{"POSITION": add(V[f] - V[0], g.FLOAT, g.VEC3, g.ARRAY_BUFFER, True)}
               for f in range(1, len(V))]
    offset = sum(len(b) for b in blobs)
    blobs.append(png.tobytes() + b"\0" * ((-len(png.tobytes())) % 4))
    views.append(g.BufferView(buffer=0, byteOffset=offset, byteLength=len(png.tobytes())))
    image_view = len(views) - 1
    prim = g.Primitive(attributes=g.Attributes(POSITION=pos, TEXCOORD_0=texc), indices=ind,
                       material=0, targets=[g.Attributes(**t) for t in targets] or None)
    mesh = g.Mesh(primitives=[prim], weights=[0.0] * len(targets) or None)
    animations = []
    if targets:
        times = (np.arange(len(V)) / fps).astype(np.float32)
        weights = np.zeros((len(V), len(targets)), np.float32)
        weights[np.arange(1, len(V)), np.arange(len(targets))] = 1.0
        t_acc = add(times, g.FLOAT, g.SCALAR, None, True)
        w_acc = add(weights.reshape(-1), g.FLOAT, g.SCALAR)
        animations = [g.Animation(name="capture", samplers=[g.AnimationSampler(
            input=t_acc, output=w_acc, interpolation="STEP")], channels=[g.AnimationChannel(
                sampler=0, target=g.AnimationChannelTarget(node=0, path="weights"))])]
    # glTF is y-up: the node turns the studio's z-up world (or a guessed camera's y-down,
    # z-forward frame) upright; the vertices stay in the result's coordinates
    h = float(np.sqrt(0.5))
    up = [-h, 0.0, 0.0, h] if m["camera"].get("calibrated", True) else [1.0, 0.0, 0.0, 0.0]
    gl = g.GLTF2(
        scene=0, scenes=[g.Scene(nodes=[0])],
        nodes=[g.Node(mesh=0, name=m["subject"], rotation=up)],
        meshes=[mesh], accessors=accessors, bufferViews=views,
        buffers=[g.Buffer(byteLength=sum(len(b) for b in blobs))],
        images=[g.Image(bufferView=image_view, mimeType="image/png")],
        samplers=[g.Sampler()], textures=[g.Texture(source=0, sampler=0)],
        materials=[g.Material(name="template", pbrMetallicRoughness=g.PbrMetallicRoughness(
            baseColorTexture=g.TextureInfo(index=0), metallicFactor=0.0, roughnessFactor=1.0))],
        animations=animations, asset=g.Asset(generator="studio-suite export"))
    gl.set_binary_blob(b"".join(blobs))
    out.mkdir(parents=True, exist_ok=True)
    p = out / "result.glb"
    with atomic_path(p) as tmp:
        gl.save_binary(str(tmp))
    return p


def export_usd(m: dict, a: dict, out: Path, fps: float) -> Path:
    from pxr import Usd, UsdGeom, Vt

    out.mkdir(parents=True, exist_ok=True)
    p = out / "result.usda"
    with atomic_path(p) as tmp:
        stage = Usd.Stage.CreateNew(str(tmp))
        # the studio's world is z-up; a guessed camera's frame has y down, so that stage says
        # y-up and /capture turns 180 degrees about x (docs/inference.md)
        calibrated = bool(m["camera"].get("calibrated", True))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if calibrated else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        frames = a["frames"]
        stage.SetStartTimeCode(float(frames[0]))
        stage.SetEndTimeCode(float(frames[-1]))
        stage.SetTimeCodesPerSecond(fps)
        root = UsdGeom.Xform.Define(stage, "/capture")
        if not calibrated:
            root.AddRotateXOp().Set(180.0)
        stage.SetDefaultPrim(root.GetPrim())
        mesh = UsdGeom.Mesh.Define(stage, f"/capture/{_usd_name(m['subject'])}")
        faces = a["faces"]
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.reshape(-1).tolist()))
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        pts = mesh.CreatePointsAttr()
        for f, V in zip(frames, a["vertices"]):
            pts.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(V, np.float32)), float(f))
        stage.GetRootLayer().Save()
    return p


def _usd_name(name: str) -> str:
    s = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    return s if s and not s[0].isdigit() else f"m_{s}"


def export_video(m: dict, a: dict, out: Path, fps: float) -> Path:
    """The mesh over the input frames (module docstring)."""
    import av
    import cv2

    from rig.camera import Camera
    from rig.formats.frames import open_frames
    from rig.formats.keypoints import read_keypoints

    cam_d = m["camera"]
    cam = Camera(cam_d["name"], tuple(cam_d["image_size"]), np.array(cam_d["K"]),
                 np.array(cam_d.get("dist", [0.0] * 5)), np.array(cam_d["R_cam_world"]),
                 np.array(cam_d["t_cam_world"]))
    src = open_frames(Path(m["source"]), [cam.name])
    kp = read_keypoints(m["inputs"]["keypoints"])
    ci = kp.cameras.index(cam.name) if cam.name in kp.cameras else None
    min_conf = float(m.get("min_confidence", 0.4))  # the model's threshold (paper Eq. 2)
    krow = {int(f): i for i, f in enumerate(kp.frames)}
    faces = a["faces"]
    out.mkdir(parents=True, exist_ok=True)
    p = out / "overlay.mp4"
    w, h = cam.image_size
    with atomic_path(p) as tmp:
        container = av.open(str(tmp), mode="w")
        stream = container.add_stream("libx264", rate=int(round(fps)))
        stream.width, stream.height = w - w % 2, h - h % 2
        stream.pix_fmt = "yuv420p"
        for f, V in zip(a["frames"], a["vertices"]):
            img = src.read_rgb(cam.name, int(f)).copy()
            draw_mesh(img, cam, V.astype(np.float64), faces)
            if ci is not None and int(f) in krow:
                for (u, v), c in zip(kp.uv[krow[int(f)], ci], kp.confidence[krow[int(f)], ci]):
                    if c >= min_conf and np.isfinite(u):
                        cv2.circle(img, (int(round(u)), int(round(v))), 3, (255, 220, 0), -1)
            frame = av.VideoFrame.from_ndarray(img[:stream.height, :stream.width], format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        container.close()
    return p


def draw_mesh(img: np.ndarray, cam, V: np.ndarray, faces: np.ndarray,
              alpha: float = 0.55) -> None:
    """Blend the flat-shaded mesh into ``img`` (H, W, 3) uint8 in place: the faces facing the
    camera, far to near (painter's order), shaded by the angle to the viewing ray."""
    import cv2

    from rig.geometry.projection import project

    Xc = V @ cam.R_cam_world.T + cam.t_cam_world
    uv = project(V, cam)
    tri = Xc[faces]  # (T, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(1)
    facing = -(n * centre).sum(1) / (np.linalg.norm(n, axis=1) * np.linalg.norm(centre, axis=1)
                                     + 1e-12)
    keep = np.flatnonzero((facing > 0) & (tri[:, :, 2] > 0.05).all(1))
    order = keep[np.argsort(-centre[keep, 2])]
    layer = img.copy()
    pts = np.round(uv[faces[order]] * 16).astype(np.int32)
    for t, poly in zip(order, pts):
        s = 0.35 + 0.65 * float(facing[t])
        cv2.fillConvexPoly(layer, poly, (int(200 * s), int(170 * s), int(255 * s)),
                           lineType=cv2.LINE_AA, shift=4)
    covered = np.zeros(img.shape[:2], np.uint8)
    for poly in pts:
        cv2.fillConvexPoly(covered, poly, 1, shift=4)
    m = covered.astype(bool)
    img[m] = (alpha * layer[m] + (1 - alpha) * img[m]).astype(np.uint8)


def export_onnx(model_folder: Path, out: Path) -> list[Path]:
    """Both networks as ONNX, checked with onnxruntime (module docstring)."""
    import onnxruntime as ort
    import torch

    from deepcap.networks.model import load_model

    model = load_model(model_folder)
    out.mkdir(parents=True, exist_ok=True)
    report: dict = {"model": str(model_folder.resolve())}
    written = []
    for name, net in (("posenet", model.posenet), ("defnet", model.defnet)):
        if net is None:
            continue
        size = net.cfg.input_size_px
        x = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
        outputs = ["theta", "alpha"] if name == "posenet" else ["A", "T"]
        p = out / f"{name}.onnx"
        with atomic_path(p) as tmp:
            torch.onnx.export(net, (x,), str(tmp), input_names=["image"], output_names=outputs,
                              dynamic_axes={"image": {0: "batch"}, **{o: {0: "batch"}
                                                                      for o in outputs}},
                              dynamo=False)
        sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"image": x.numpy()})
        with torch.no_grad():
            want = [t.numpy() for t in net(x)]
        diff = max(float(np.abs(g_ - w_).max()) for g_, w_ in zip(got, want))
        scale = max(float(np.abs(w_).max()) for w_ in want)
        report[name] = {"file": p.name, "input": [None, 3, size, size], "outputs": outputs,
                        "max_abs_difference": diff, "max_abs_output": scale,
                        "note": "RGB in [0, 1], background 0, the crop of rig.geometry.crops"}
        if diff > 1e-3 * max(1.0, scale):
            raise ConfigError(f"{p}: onnxruntime differs from PyTorch by {diff:.3g}")
        written.append(p)
    atomic_write_text(out / "onnx.yaml", dump_yaml(report))
    return written


def export(path: Path, fmt: str, out: Path, fps: float | None = None) -> list[Path]:
    """Export ``path`` (a result; a model folder for ``onnx``) as ``fmt`` into ``out``."""
    if fmt not in FORMATS:
        raise ConfigError(f"--to must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "onnx":
        if (path / "model.yaml").is_file():
            return export_onnx(path, out)
        m, _ = read_result(path)
        return export_onnx(Path(m["model"]), out)
    m, a = read_result(path)
    rate = fps or _source_rate(m) or DEFAULT_FPS
    if fmt in ("obj", "ply"):
        return export_meshes(m, a, out, fmt)
    if fmt == "gltf":
        return [export_gltf(m, a, out, rate)]
    if fmt == "usd":
        return [export_usd(m, a, out, rate)]
    return [export_video(m, a, out, rate)]


def _source_rate(m: dict) -> float | None:
    try:
        from rig.formats.frames import open_frames

        src = open_frames(Path(m["source"]), [m["camera"]["name"]])
        return src.frame_rate_hz
    except Exception:  # noqa: BLE001 - the rate is a nicety; the default applies
        return None
