"""Reading a ``studio-dataset/1`` folder (docs/dataset-format.md) for training: a memory-mapped
reader, a torch ``Dataset`` that returns one sample (a camera at a frame) with the multi-view
supervision of its frame, the paper's foreground colour augmentation (brightness, contrast,
saturation, hue; Sec. 3.1) and a seeded sampler of random cameras and frames.

Sample (``StudioTrainingDataset[i]``), S = input size (256), D = DT size (350), C cameras,
M = 21 landmarks; float tensors are float32:

- ``image`` (3, S, S) RGB in [0, 1], augmented on the foreground, background 0;
  ``mask`` (1, S, S) {0, 1};
- ``frame`` (), ``camera`` () int64 (index in the dataset's camera list), ``index`` () int64;
- ``input_K`` (3, 3) intrinsics of the input crop's camera; ``input_crop`` (5,) [x0, y0,
  scale_x, scale_y, size]; ``input_keypoints`` (M, 2) the input camera's keypoints in crop pixels;
  ``input_confidence`` (M,);
- multi-view, every camera of the frame (``views`` (C,) bool: the camera has a sample there;
  where it has not, everything below is 0): ``keypoints`` (C, M, 2) full-image pixels,
  ``confidence`` (C, M) (0 where missing, so 0 means "no supervision"), ``dt`` (C, D, D),
  ``dt_scale`` (C, 2) and ``dt_offset`` (C, 2) with ``u_dt = dt_scale * u + dt_offset``
  (deepcap's convention), ``dt_K`` (C, 3, 3);
- ``augment`` (4,) the drawn factors [brightness, contrast, saturation, hue shift].

Full cameras (R, t, distortion) are the same for every sample: :meth:`DatasetReader.cameras`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.formats.arrays import ArraySpec, read_npy, read_npz
from rig.formats.yamlio import load_yaml
from rig.names import name_problem

DATASET_FORMAT = "studio-dataset/1"


FIELD_SHAPES: dict[str, tuple] = {
    "image": (None, None, 3), "mask": (None, None), "input_crop": (5,), "input_K": (3, 3),
    "dt": (None, None), "dt_crop": (5,), "dt_K": (3, 3), "keypoints": (None, 2),
    "confidence": (None,), "frame": (), "camera": (),
}
"""The fields a reader uses and their per-sample shapes (None: the size the manifest states)."""
_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,127}$")
"""Shard and field names become file names: no separators, no '..', no leading dot."""


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _names(mpath: Path, value: object, key: str) -> list[str]:
    if (not isinstance(value, list) or not value
            or not all(isinstance(v, str) and v for v in value)):
        raise FileFormatError(mpath, "expected a non-empty list of names", field=key)
    if len(set(value)) != len(value):
        raise FileFormatError(mpath, "names must be unique", field=key)
    return list(value)


def _plain(mpath: Path, name: object, key: str) -> str:
    if not isinstance(name, str) or not _PLAIN_NAME.match(name) or ".." in name:
        raise FileFormatError(mpath, f"expected a plain file name (letters, digits, '.', '_', "
                                     f"'-'), got {name!r}", field=key)
    return name


def _fields(mpath: Path, fields: object) -> dict[str, dict]:
    if not isinstance(fields, dict):
        raise FileFormatError(mpath, "expected a mapping of field name to {shape, dtype}",
                              field="fields")
    for name, spec in fields.items():
        _plain(mpath, name, "fields")
        key = f"fields.{name}"
        if not isinstance(spec, dict):
            raise FileFormatError(mpath, "expected {shape: [...], dtype: ...}", field=key)
        shape = spec.get("shape")
        if not isinstance(shape, list) or not all(_is_int(n) and n >= 0 for n in shape):
            raise FileFormatError(mpath, f"expected a list of sizes, got {shape!r}",
                                  field=f"{key}.shape")
        try:
            dtype = np.dtype(spec.get("dtype"))
        except (TypeError, ValueError):
            dtype = None
        if not isinstance(spec.get("dtype"), str) or dtype is None or dtype.hasobject:
            raise FileFormatError(mpath, f"expected a numpy dtype name, got "
                                         f"{spec.get('dtype')!r}", field=f"{key}.dtype")
    for name, want in FIELD_SHAPES.items():
        if name not in fields:
            raise FileFormatError(mpath, "missing field (written by `studio dataset`)",
                                  field=f"fields.{name}")
        got = tuple(fields[name]["shape"])
        if len(got) != len(want) or any(w is not None and w != g for w, g in zip(want, got)):
            pretty = "[" + ", ".join("?" if w is None else str(w) for w in want) + "]"
            raise FileFormatError(mpath, f"expected shape {pretty}, got {list(got)}",
                                  field=f"fields.{name}.shape")
    return fields


def _shards(mpath: Path, shards: object) -> list[dict]:
    if not isinstance(shards, list):
        raise FileFormatError(mpath, "expected a list of {name, frames, samples}", field="shards")
    for i, s in enumerate(shards):
        if not isinstance(s, dict) or not _is_int(s.get("samples")) or s["samples"] < 0:
            raise FileFormatError(mpath, f"expected {{name, frames, samples >= 0}}, got {s!r}",
                                  field=f"shards[{i}]")
        _plain(mpath, s.get("name"), f"shards[{i}].name")
    if len({s["name"] for s in shards}) != len(shards):
        raise FileFormatError(mpath, "shard names must be unique", field="shards")
    return shards


class DatasetReader:
    """Random access to the samples of a dataset folder; shard arrays are memory-mapped on first
    use (in each process: safe to use from DataLoader workers).

    Every manifest key the reader uses is checked (presence and type), ``index.npy`` against
    the manifest, and each shard array's shape and dtype against the manifest's ``fields``
    before it is mapped; problems are :class:`FileFormatError` naming the file and the field.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        mpath = self.path / "dataset.yaml"
        if not mpath.is_file():
            hint = (" (the build did not finish: rerun `studio dataset` to resume it)"
                    if (self.path / "build.json").is_file() else "")
            raise FileFormatError(self.path, f"not a dataset: no dataset.yaml{hint}")
        self.manifest = load_yaml(mpath)
        if not isinstance(self.manifest, dict) or self.manifest.get("format") != DATASET_FORMAT:
            raise FileFormatError(mpath, f"expected format {DATASET_FORMAT!r}", field="format")
        m = self.manifest
        for key in ("cameras", "fields", "shards", "counts"):
            if key not in m:
                raise FileFormatError(mpath, "missing key (docs/dataset-format.md lists the "
                                             "manifest)", field=key)
        self.camera_names: list[str] = _names(mpath, m.get("cameras"), "cameras")
        for name in self.camera_names:  # a camera's views become OUT/<camera>/ elsewhere
            if (problem := name_problem(name)) is not None:
                raise FileFormatError(mpath, f"camera name {name!r}: {problem}", field="cameras")
        if m.get("landmarks") is not None:
            _names(mpath, m["landmarks"], "landmarks")
        self.fields: dict = _fields(mpath, m.get("fields"))
        shards = _shards(mpath, m.get("shards"))
        self.shards: list[str] = [s["name"] for s in shards]
        self.shard_samples: list[int] = [s["samples"] for s in shards]
        counts = m.get("counts")
        if not isinstance(counts, dict) or not _is_int(counts.get("samples")):
            raise FileFormatError(mpath, "expected a mapping with samples: int", field="counts")
        ipath = self.path / "index.npy"
        self.index = read_npy(ipath, ArraySpec((None, 4), kind="iu"),
                              expected="(N, 4) int64 frame, camera, shard, row")
        self._check_index(ipath, counts["samples"])
        frames = np.unique(self.index[:, 0])
        self.frames = frames
        """(F,) trigger indices with at least one sample."""
        self.table = np.full((len(frames), len(self.camera_names)), -1, np.int64)
        """(F, C) sample number of each frame and camera, -1 where skipped."""
        self.table[np.searchsorted(frames, self.index[:, 0]), self.index[:, 1]] = np.arange(
            len(self.index))
        self._maps: dict[tuple[int, str], np.ndarray] = {}

    def _check_index(self, ipath: Path, n_samples: int) -> None:
        idx = self.index.astype(np.int64, copy=False)
        if len(idx) != n_samples:
            raise FileFormatError(ipath, f"holds {len(idx)} samples, dataset.yaml says "
                                         f"{n_samples}")
        if not len(idx):
            return
        frame, camera, shard, row = idx.T
        for what, col, hi in (("frame", frame, None), ("camera", camera, len(self.camera_names)),
                              ("shard", shard, len(self.shards))):
            bad = (col < 0) | (col >= hi if hi is not None else False)
            if bad.any():
                i = int(np.argmax(bad))
                raise FileFormatError(ipath, f"row {i}: {what} {int(col[i])} out of range"
                                             + (f" 0..{hi - 1}" if hi is not None else ""))
        limit = np.asarray(self.shard_samples, np.int64)[shard]
        bad = (row < 0) | (row >= limit)
        if bad.any():
            i = int(np.argmax(bad))
            raise FileFormatError(ipath, f"row {i}: row {int(row[i])} of shard "
                                         f"{self.shards[int(shard[i])]!r} out of range "
                                         f"0..{int(limit[i]) - 1}")
        pairs = frame * len(self.camera_names) + camera
        if len(np.unique(pairs)) != len(pairs):
            raise FileFormatError(ipath, "two samples for the same frame and camera")

    def __len__(self) -> int:
        return len(self.index)

    @property
    def input_size(self) -> int:
        return int(self.fields["image"]["shape"][0])

    @property
    def dt_size(self) -> int:
        return int(self.fields["dt"]["shape"][0])

    def cameras(self) -> dict[str, np.ndarray]:
        """The full cameras: names (C,), image_size (C, 2), K (C, 3, 3), dist (C, 14),
        R_cam_world (C, 3, 3), t_cam_world (C, 3)."""
        C = len(self.camera_names)
        path = self.path / "cameras.npz"
        out = read_npz(path, {
            "names": ArraySpec((C,), kind="U"), "image_size": ArraySpec((C, 2), kind="iu"),
            "K": ArraySpec((C, 3, 3), kind="f", finite=True),
            "dist": ArraySpec((C, None), kind="f", finite=True),
            "R_cam_world": ArraySpec((C, 3, 3), kind="f", finite=True),
            "t_cam_world": ArraySpec((C, 3), kind="f", finite=True)},
            expected="the full cameras written by `studio dataset`")
        if out["names"].tolist() != self.camera_names:
            raise FileFormatError(path, f"cameras {out['names'].tolist()} differ from "
                                        f"dataset.yaml's {self.camera_names}", field="names")
        return out

    def _array(self, shard: int, name: str) -> np.ndarray:
        key = (shard, name)
        a = self._maps.get(key)
        if a is None:
            p = self.path / "shards" / self.shards[shard] / f"{name}.npy"
            if name not in self.fields:
                raise FileFormatError(self.path / "dataset.yaml", f"no field {name!r}",
                                      field="fields")
            if not p.is_file():
                raise FileFormatError(p, "shard array missing (rerun `studio dataset` to "
                                         "rebuild the shard)")
            spec = self.fields[name]
            a = read_npy(p, ArraySpec((self.shard_samples[shard], *spec["shape"]),
                                      dtype=spec["dtype"]), mmap_mode="r",
                         expected=f"the {name!r} array of shard {self.shards[shard]!r}")
            self._maps[key] = a
        return a

    def read(self, i: int, names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """The stored arrays of sample ``i`` (copies)."""
        frame, camera, shard, row = (int(v) for v in self.index[i])
        out = {name: np.array(self._array(shard, name)[row])
               for name in (names or tuple(self.fields))}
        return out

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = {}  # memory maps are reopened in each worker
        return state


def crop_affine_of(crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scale`` and ``offset`` (..., 2) with ``u_crop = scale * u + offset`` of stored crop
    rows (..., 5) ``[x0, y0, scale_x, scale_y, size]`` (``u_crop = (u - x0 + 0.5) s - 0.5``)."""
    crop = np.asarray(crop)
    return crop[..., 2:4], crop[..., 2:4] * (0.5 - crop[..., 0:2]) - 0.5


def frame_views(reader: DatasetReader, frame_row: int, dt_dtype: torch.dtype = torch.float32,
                with_dt: bool = True, cameras: np.ndarray | None = None
                ) -> dict[str, torch.Tensor]:
    """The multi-view supervision of one frame (row ``frame_row`` of ``reader.frames``), float32:
    ``keypoints`` (C, M, 2) full-image pixels (0 where missing), ``confidence`` (C, M) (0 where
    missing or the camera has no sample), ``dt`` (C, D, D) (``dt_dtype``: float16 keeps the
    stored values and halves the copy), ``dt_scale`` and ``dt_offset`` (C, 2) with
    ``u_dt = dt_scale * u + dt_offset``, ``dt_K`` (C, 3, 3), ``views`` (C,) bool.
    ``with_dt=False`` leaves out the distance images (``dt``), the bulk of the bytes (PoseNet's
    losses need only the keypoints). ``cameras`` (C,) bool, if given, keeps only those cameras'
    views (the others read as missing: the camera-count ablation of the paper's Table 3).

    A frame's samples are consecutive rows of one shard (docs/dataset-format.md), so each field
    is one slice of its memory map."""
    r = reader
    C, M, D = len(r.camera_names), len(r.manifest.get("landmarks") or range(21)), r.dt_size
    present = r.table[frame_row] >= 0
    samples = r.table[frame_row, present]
    shard = int(r.index[samples[0], 2])
    rows = r.index[samples, 3]
    lo, hi = int(rows.min()), int(rows.max()) + 1
    if np.any(r.index[samples, 2] != shard) or hi - lo != len(rows):
        raise FileFormatError(r.path, f"frame {int(r.frames[frame_row])}: its samples are not "
                                      f"consecutive rows of one shard")
    views = present
    if cameras is not None:
        if np.shape(cameras) != (C,):
            raise ShapeError(f"cameras must be a ({C},) bool mask, got shape "
                             f"{np.shape(cameras)}")
        views = present & np.asarray(cameras, bool)
    cams = np.flatnonzero(views)
    pick = r.index[r.table[frame_row, cams], 3] - lo

    def field(name: str) -> np.ndarray:
        return np.asarray(r._array(shard, name)[lo:hi])[pick]

    kp = np.zeros((C, M, 2), np.float32)
    conf = np.zeros((C, M), np.float32)
    dt = torch.zeros((C, D, D) if with_dt else (C, 0, 0), dtype=dt_dtype)
    scale = np.zeros((C, 2), np.float32)
    offset = np.zeros((C, 2), np.float32)
    K = np.zeros((C, 3, 3), np.float32)
    k = field("keypoints")
    kp[cams] = np.where(np.isfinite(k), k, 0.0)
    conf[cams] = field("confidence")
    if with_dt:
        dt[torch.from_numpy(cams)] = torch.from_numpy(field("dt")).to(dt_dtype)
    scale[cams], offset[cams] = crop_affine_of(field("dt_crop"))
    K[cams] = field("dt_K")
    out = {"keypoints": torch.from_numpy(kp), "confidence": torch.from_numpy(conf),
           "dt_scale": torch.from_numpy(scale),
           "dt_offset": torch.from_numpy(offset), "dt_K": torch.from_numpy(K),
           "views": torch.from_numpy(views)}
    if with_dt:
        out["dt"] = dt
    return out


@dataclass
class AugmentConfig:
    """Foreground colour augmentation (paper Sec. 3.1). Each factor is drawn uniformly; the
    background stays 0. Applied in this order: brightness, contrast, saturation, hue."""

    brightness: float = 0.3
    """Brightness factor in [1 - b, 1 + b]: RGB times the factor."""
    contrast: float = 0.3
    """Contrast factor in [1 - c, 1 + c] about the foreground's mean grey."""
    saturation: float = 0.3
    """Saturation factor in [1 - s, 1 + s]: blend with the pixel's grey."""
    hue: float = 0.05
    """Hue shift in [-h, h] turns of the HSV hue circle (at most 0.5)."""

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"AugmentConfig.{name} must be in [0, 1)")
        if not 0 <= self.hue <= 0.5:
            raise ConfigError("AugmentConfig.hue must be in [0, 0.5]")

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """(4,) [brightness, contrast, saturation, hue shift]."""
        u = rng.uniform(-1.0, 1.0, 4)
        return np.array([1 + self.brightness * u[0], 1 + self.contrast * u[1],
                         1 + self.saturation * u[2], self.hue * u[3]])


GREY = np.array([0.299, 0.587, 0.114], np.float32)


def augment_foreground(image: np.ndarray, mask: np.ndarray, factors: np.ndarray) -> np.ndarray:
    """Apply [brightness, contrast, saturation, hue] ``factors`` to the foreground of ``image``
    (H, W, 3) float32 RGB in [0, 1] where ``mask`` (H, W) is true; the result is clamped to
    [0, 1] and the background is 0. Identity factors (1, 1, 1, 0) leave the foreground bit for
    bit. The hue shift goes through OpenCV's float HSV (exact, not quantised). numpy and OpenCV
    on purpose: per-sample work stays cheap and single-threaded in and out of DataLoader
    workers."""
    import cv2

    b, c, s, h = (float(v) for v in factors)
    x = np.asarray(image, dtype=np.float32)
    if b != 1:
        x = np.clip(x * np.float32(b), 0, 1)
    if c != 1:
        mean = np.float32((x[mask] @ GREY).mean()) if mask.any() else np.float32(0)
        x = np.clip((x - mean) * np.float32(c) + mean, 0, 1)
    if s != 1:
        g = (x @ GREY)[..., None]
        x = np.clip(g + (x - g) * np.float32(s), 0, 1)
    if h != 0:
        hsv = cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2HSV)  # H in degrees
        hsv[..., 0] = (hsv[..., 0] + np.float32(360 * h)) % np.float32(360)
        x = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0, 1)
    return np.where(mask[..., None], x, np.float32(0))


def _rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB in [0, 1] -> H in degrees [0, 360), S, V (OpenCV's float formulas)."""
    r, g, b = x.unbind(-3)
    v, _ = x.max(-3)
    mn, _ = x.min(-3)
    d = v - mn
    s = torch.where(v > 0, d / v.clamp_min(1e-12), torch.zeros_like(v))
    dd = d.clamp_min(1e-12)
    h = torch.where(v == r, 60 * (g - b) / dd,
                    torch.where(v == g, 120 + 60 * (b - r) / dd, 240 + 60 * (r - g) / dd))
    h = torch.where(d > 0, h, torch.zeros_like(h))
    return torch.stack([torch.remainder(h, 360.0), s, v], dim=-3)


def _hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    h, s, v = hsv.unbind(-3)
    k = lambda n: torch.remainder(n + h / 60.0, 6.0)  # noqa: E731
    f = lambda n: v - v * s * torch.clamp(torch.minimum(k(n), 4 - k(n)), 0, 1)  # noqa: E731
    return torch.stack([f(5), f(3), f(1)], dim=-3)


def augment_batch(image: torch.Tensor, mask: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """:func:`augment_foreground` for a batch on any device (a GPU trainer's version, for
    samples loaded with ``defer_augmentation``).

    Args:
        image: (B, 3, H, W) RGB in [0, 1]; mask: (B, 1, H, W) {0, 1}; factors: (B, 4)
            [brightness, contrast, saturation, hue shift] (the samples' ``augment``).
    Returns:
        (B, 3, H, W), the foreground augmented and clamped, the background 0.
    """
    f = factors.to(image.dtype)
    b, c, s, h = (f[:, i, None, None, None] for i in range(4))
    fg = mask > 0.5
    grey_w = torch.tensor(GREY, dtype=image.dtype, device=image.device)[None, :, None, None]
    x = image
    # each step is skipped where its factor is the identity, as in augment_foreground
    x = torch.where(b != 1, torch.clamp(x * b, 0, 1), x)
    grey = (x * grey_w).sum(1, keepdim=True)
    n = fg.sum((1, 2, 3), keepdim=True).clamp_min(1)
    mean = (grey * fg).sum((1, 2, 3), keepdim=True) / n
    x = torch.where(c != 1, torch.clamp((x - mean) * c + mean, 0, 1), x)
    g = (x * grey_w).sum(1, keepdim=True)
    x = torch.where(s != 1, torch.clamp(g + (x - g) * s, 0, 1), x)
    hsv = _rgb_to_hsv(x)
    hsv = torch.cat([torch.remainder(hsv[:, :1] + 360 * h, 360.0), hsv[:, 1:]], dim=1)
    x = torch.where(h != 0, torch.clamp(_hsv_to_rgb(hsv), 0, 1), x)
    return torch.where(fg, x, torch.zeros_like(x))


class StudioTrainingDataset(Dataset):
    """Samples of a dataset folder as tensors (module docstring for the keys and shapes).

    Indexing with an int gives sample i with augmentation drawn from (seed, i); the
    :class:`RandomViewSampler` passes (i, draw) pairs so that every draw gets its own
    augmentation, the same for any number of workers.
    """

    def __init__(self, path: str | Path, augment: AugmentConfig | None = None, *, seed: int = 0,
                 multiview: bool = True, dt_dtype: torch.dtype = torch.float32,
                 defer_augmentation: bool = False, with_dt: bool = True,
                 cameras: np.ndarray | None = None) -> None:
        self.reader = DatasetReader(path)
        self.cameras = None if cameras is None else np.asarray(cameras, bool)
        """(C,) bool: only these cameras' views supervise (:func:`frame_views`); None: all."""
        self.with_dt = with_dt
        """Include every view's distance image (``dt``) in multi-view samples."""
        self.defer_augmentation = defer_augmentation
        """Draw the factors (``augment``) but leave the image as stored: the trainer applies
        them to the batch on its device with :func:`augment_batch`."""
        self.augment = augment
        self.seed = int(seed)
        self.multiview = multiview
        self.dt_dtype = dt_dtype
        """dtype of the ``dt`` entry: float16 is the stored precision at half the bytes (convert
        on the GPU)."""

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        i, draw = (item, item) if isinstance(item, (int, np.integer)) else item
        i, draw = int(i), int(draw)
        r = self.reader
        a = r.read(i, ("image", "mask", "input_crop", "input_K", "keypoints", "confidence"))
        frame, camera = int(r.index[i, 0]), int(r.index[i, 1])
        image = a["image"].astype(np.float32) / np.float32(255)  # (S, S, 3)
        mask = a["mask"] > 127
        if self.augment is not None:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, draw]))
            factors = self.augment.draw(rng)
            if not self.defer_augmentation:
                image = augment_foreground(image, mask, factors)
        else:
            factors = np.array([1.0, 1.0, 1.0, 0.0])
        x0, y0, sx, sy, _ = a["input_crop"]
        conf = a["confidence"]
        kp_crop = (a["keypoints"] - np.array([x0, y0]) + 0.5) * np.array([sx, sy]) - 0.5
        kp_crop = np.where(np.isfinite(kp_crop), kp_crop, 0.0).astype(np.float32)
        out = {"image": torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))),
               "mask": torch.from_numpy(mask[None].astype(np.float32)),
               "frame": torch.tensor(frame), "camera": torch.tensor(camera),
               "index": torch.tensor(i),
               "input_K": torch.from_numpy(a["input_K"].astype(np.float32)),
               "input_crop": torch.from_numpy(a["input_crop"].astype(np.float32)),
               "input_keypoints": torch.from_numpy(kp_crop),
               "input_confidence": torch.from_numpy(conf.astype(np.float32)),
               "augment": torch.from_numpy(factors.astype(np.float32))}
        if self.multiview:
            out.update(frame_views(r, int(np.searchsorted(r.frames, frame)), self.dt_dtype,
                                   self.with_dt, self.cameras))
        return out


class RandomViewSampler(Sampler):
    """Random (camera, frame) samples: a seeded permutation of the samples per epoch (or draws
    with replacement), yielding (sample, draw number) pairs; epoch e uses the generator seeded
    with (seed, e), so the sequence does not depend on the number of workers."""

    def __init__(self, n_samples: int, seed: int = 0, *, replacement: bool = False,
                 num_samples: int | None = None) -> None:
        if n_samples < 1:
            raise ConfigError("the dataset has no samples")
        self.n, self.seed, self.replacement = n_samples, int(seed), replacement
        self.num_samples = num_samples or n_samples
        self.epoch = 0

    def __len__(self) -> int:
        return self.num_samples

    def __iter__(self) -> Iterator[tuple[int, int]]:
        state = np.random.SeedSequence([self.seed, self.epoch]).generate_state(2)
        g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
        if self.replacement:
            order = torch.randint(self.n, (self.num_samples,), generator=g)
        else:
            reps = math.ceil(self.num_samples / self.n)
            order = torch.cat([torch.randperm(self.n, generator=g) for _ in range(reps)])
            order = order[:self.num_samples]
        base = self.epoch * self.num_samples
        self.epoch += 1
        for k, i in enumerate(order.tolist()):
            yield i, base + k


def make_loader(path: str | Path, batch_size: int = 8, *, seed: int = 0, workers: int = 0,
                augment: AugmentConfig | None = None, multiview: bool = True,
                replacement: bool = False, drop_last: bool = True,
                dt_dtype: torch.dtype = torch.float32, pin_memory: bool = False,
                defer_augmentation: bool = False) -> DataLoader:
    """A DataLoader of random cameras and frames of the dataset at ``path`` with the paper's
    augmentation (``AugmentConfig()`` when ``augment`` is None; pass ``AugmentConfig(0, 0, 0,
    0)`` for none). Batches are dicts of the sample keys with a leading batch dim B.
    For GPU training: ``dt_dtype=torch.float16``, ``pin_memory`` and ``defer_augmentation``
    (then apply :func:`augment_batch` to each batch on the GPU)."""
    ds = StudioTrainingDataset(path, augment if augment is not None else AugmentConfig(),
                               seed=seed, multiview=multiview, dt_dtype=dt_dtype,
                               defer_augmentation=defer_augmentation)
    sampler = RandomViewSampler(len(ds), seed, replacement=replacement)
    return DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=workers,
                      drop_last=drop_last, persistent_workers=False, pin_memory=pin_memory,
                      multiprocessing_context="spawn" if workers > 0 else None)
