"""The building blocks of the ``studio report`` page (:mod:`rig.cli.report`): pictures as data
URIs, tables, image rows, the Markdown of ``eval/tables.md``, crops, and meshes drawn over frames.

Meshes are drawn with OpenCV: the faces that face the camera, far to near (painter's order),
flat-shaded by the angle to the viewing ray and blended over the frame; for a closed mesh with
its back faces left out that needs no depth buffer.
"""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from rig.errors import ConfigError

JPEG_QUALITY = 85
STRIP_HEIGHT_PX = 300
"""Height of each picture of an image strip (crops around the subject)."""


# ------------------------------------------------------------------------------- pictures
class Images:
    """Pictures as ``<img>`` tags with data URIs; counts the bytes against the page budget."""

    def __init__(self) -> None:
        self.bytes = 0
        self.count = 0

    def _tag(self, mime: str, data: bytes, alt: str, width: int | None) -> str:
        self.bytes += len(data)
        self.count += 1
        w = "" if width is None else f' width="{int(width)}"'
        return (f'<img src="data:{mime};base64,{base64.b64encode(data).decode("ascii")}"'
                f' alt="{html.escape(alt)}"{w}>')

    def jpeg(self, rgb: np.ndarray, alt: str, width: int | None = None) -> str:
        """``rgb`` (H, W, 3) uint8 as a JPEG."""
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise ConfigError(f"cannot encode the picture {alt!r} as JPEG")
        return self._tag("image/jpeg", buf.tobytes(), alt, width)

    def png(self, image: np.ndarray, alt: str, width: int | None = None) -> str:
        """``image`` (H, W) or (H, W, 3) RGB uint8 as a PNG (masks, error images)."""
        bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        if not ok:
            raise ConfigError(f"cannot encode the picture {alt!r} as PNG")
        return self._tag("image/png", buf.tobytes(), alt, width)

    def figure(self, fig, alt: str) -> str:
        """A matplotlib figure as a PNG (closed afterwards)."""
        import io

        import matplotlib.pyplot as plt

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        return self._tag("image/png", buf.getvalue(), alt, None)

    def data_uri(self, uri: str, alt: str) -> str:
        """An image that already is a ``data:image/png|jpeg;base64,`` URI (the calibration
        report's plots)."""
        if not re.fullmatch(r"data:image/(png|jpeg);base64,[A-Za-z0-9+/=\s]+", uri):
            return ""
        self.bytes += len(uri)
        self.count += 1
        return f'<img src="{uri}" alt="{html.escape(alt)}">'


@dataclass
class Section:
    body: str
    ran: bool = True
    """False: the stage's outputs are not there (the body is the "not run" note)."""
    title: str = ""
    """Set by the page from its table of sections."""


# --------------------------------------------------------------------------------- markup
def esc(v: Any) -> str:
    return html.escape(str(v))


def not_run(what: str, command: str) -> str:
    return f'<p class="note">Not run: no {esc(what)} (<code>{esc(command)}</code>).</p>'


def table(header: Sequence[str], rows: Iterable[Sequence[Any]], cls: str = "") -> str:
    """An HTML table; cells are escaped unless they are :class:`Raw`."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c if isinstance(c, Raw) else esc(c)}</td>"
                                    for c in row) + "</tr>" for row in rows)
    c = f' class="{cls}"' if cls else ""
    return f"<table{c}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


class Raw(str):
    """Table cell HTML that is not escaped."""


def fmt(v: Any, digits: int = 2) -> str:
    """A value for a cell: floats with ``digits`` decimals, None and NaN as ``-``."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "-"
        s = f"{v:.{digits}f}"
        return s[1:] if s.startswith("-") and float(s) == 0 else s  # no "-0.00"
    return str(v)


def fmt_g(v: Any) -> str:
    """A number of any size (losses, metrics) with 4 significant digits."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return "-" if not np.isfinite(v) else f"{v:.4g}"
    return fmt(v)


def figure_row(cells: Sequence[tuple[str, str]]) -> str:
    """Pictures side by side, each with a caption: ``[(img_tag, caption)]``."""
    return '<div class="row">' + "".join(
        f"<figure>{img}<figcaption>{cap}</figcaption></figure>" for img, cap in cells) + "</div>"


# ---------------------------------------------------------------------------------- crops
def resize_to_height(img: np.ndarray, height: int) -> np.ndarray:
    h, w = img.shape[:2]
    if h == height:
        return img
    scale = height / h
    return cv2.resize(img, (max(1, round(w * scale)), height),
                      interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def resize_to_width(img: np.ndarray, width: int) -> np.ndarray:
    h, w = img.shape[:2]
    if w <= width:
        return img
    return cv2.resize(img, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def crop_box(mask_or_points: np.ndarray, size: tuple[int, int], margin: float = 0.12
             ) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` around a mask (H, W) or pixels (P, 2), with ``margin`` of its size
    on each side, clipped to the image ``size`` (width, height); the whole image when empty."""
    w, h = size
    if mask_or_points.ndim == 2 and mask_or_points.shape == (h, w):
        ys, xs = np.nonzero(mask_or_points)
    else:
        pts = mask_or_points[np.isfinite(mask_or_points).all(axis=1)]
        xs, ys = pts[:, 0], pts[:, 1]
        inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        xs, ys = xs[inside], ys[inside]
    if len(xs) == 0:
        return 0, 0, w, h
    x0, x1, y0, y1 = float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
    pad = margin * max(x1 - x0, y1 - y0, 16.0)
    return (max(0, int(x0 - pad)), max(0, int(y0 - pad)), min(w, int(np.ceil(x1 + pad)) + 1),
            min(h, int(np.ceil(y1 + pad)) + 1))


def evenly(items: Sequence, n: int) -> list:
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


# ------------------------------------------------------------------------- mesh drawing
# ------------------------------------------------------------------------- mesh drawing
def draw_mesh(img: np.ndarray, camera, vertices: np.ndarray, faces: np.ndarray,
              colour: tuple[int, int, int], alpha: float = 0.6) -> None:
    """Blend the flat-shaded mesh into ``img`` (H, W, 3) uint8 RGB in place.

    ``vertices`` (N, 3) world metres, ``faces`` (T, 3). The faces whose front the camera sees
    are filled far to near (painter's order), each shaded by the cosine between its normal and
    the viewing ray; a closed mesh needs no depth buffer with back faces left out."""
    from rig.geometry.projection import project

    V = np.asarray(vertices, dtype=np.float64)
    Xc = V @ camera.R_cam_world.T + camera.t_cam_world  # (N, 3)
    uv = project(V, camera)  # (N, 2)
    tri = Xc[faces]  # (T, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centre = tri.mean(axis=1)
    facing = -(n * centre).sum(1) / (np.linalg.norm(n, axis=1) * np.linalg.norm(centre, axis=1)
                                     + 1e-12)
    ok = (facing > 0) & (tri[:, :, 2] > 0.05).all(1) & np.isfinite(uv[faces]).all((1, 2))
    keep = np.flatnonzero(ok)
    order = keep[np.argsort(-centre[keep, 2])]
    layer = img.copy()
    covered = np.zeros(img.shape[:2], np.uint8)
    pts = np.round(uv[faces[order]] * 16).astype(np.int32)  # 4 fractional bits
    for t, poly in zip(order, pts):
        s = 0.3 + 0.7 * float(facing[t])
        cv2.fillConvexPoly(layer, poly, tuple(int(c * s) for c in colour), lineType=cv2.LINE_AA,
                           shift=4)
        cv2.fillConvexPoly(covered, poly, 1, shift=4)
    m = covered.astype(bool)
    img[m] = (alpha * layer[m] + (1 - alpha) * img[m]).astype(np.uint8)


def mesh_box(camera, vertex_sets: Iterable[np.ndarray], uv: np.ndarray | None = None,
             margin: float = 0.08) -> tuple[int, int, int, int]:
    """One crop box (see :func:`crop_box`) around every mesh of ``vertex_sets`` ((N, 3) each,
    world metres) projected into ``camera``, and the pixels ``uv`` (P, 2) (e.g. the detected
    keypoints: a mesh placed wrongly must not crop the person away)."""
    from rig.geometry.projection import project

    pts = [project(np.asarray(v, dtype=np.float64), camera) for v in vertex_sets]
    if uv is not None:
        pts.append(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    return crop_box(np.concatenate(pts) if pts else np.zeros((0, 2)), camera.image_size, margin)


def mesh_strip(images: Images, source, camera, frames: Sequence[int],
               vertices: Sequence[np.ndarray | None], faces: np.ndarray | None,
               colour: tuple[int, int, int], label: str, box: tuple[int, int, int, int],
               dots: Sequence[np.ndarray | None] | None = None) -> str:
    """``source``'s frames of ``camera``, cropped to ``box`` (one box for a whole strip so that
    its pictures line up), with ``vertices[i]`` (N, 3) drawn over frame i (None: the frame
    alone) and ``dots[i]`` (P, 2) pixels marked (None: none)."""
    cells = []
    for i, f in enumerate(frames):
        if not source.has(camera.name, int(f)):
            cells.append(("", f"frame {int(f)}: no image"))
            continue
        img = source.read_rgb(camera.name, int(f))
        img = img[box[1]:box[3], box[0]:box[2]].copy()
        v = vertices[i]
        if v is not None and faces is not None:
            shifted = _shifted(camera, box[0], box[1], img.shape[1], img.shape[0])
            draw_mesh(img, shifted, v, faces, colour)
        if dots is not None and dots[i] is not None:
            r = max(2, round(0.006 * max(camera.image_size)))
            for u, v in np.asarray(dots[i]).reshape(-1, 2):
                if np.isfinite(u) and np.isfinite(v):
                    cv2.circle(img, (round(u - box[0]), round(v - box[1])), r, (255, 220, 0),
                               -1, cv2.LINE_AA)
        img = resize_to_height(img, STRIP_HEIGHT_PX)
        cells.append((images.jpeg(img, f"{label}, {camera.name}, frame {int(f)}"),
                      f"frame {int(f)}"))
    return figure_row(cells)


def _shifted(camera, dx: int, dy: int, width: int, height: int):
    """``camera`` for the crop starting at pixel (dx, dy)."""
    c = camera.copy()
    K = c.K.copy()
    K[0, 2] -= dx
    K[1, 2] -= dy
    c.K = K
    c.image_size = (width, height)
    return c


# ---------------------------------------------------------------------------------- masks
def error_image(mask: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB: agreed foreground light grey, background dark, false positives (keyed,
    not in the truth) red, false negatives (in the truth, not keyed) blue."""
    out = np.full(mask.shape + (3,), 35, np.uint8)
    out[mask & truth] = (215, 215, 215)
    out[mask & ~truth] = (235, 40, 40)
    out[~mask & truth] = (40, 120, 255)
    return out


def worst_window(mask: np.ndarray, truth: np.ndarray, size: int) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of the ``size`` x ``size`` window holding the most wrong pixels."""
    wrong = (mask != truth).astype(np.float32)
    h, w = wrong.shape
    size = min(size, h, w)
    score = cv2.boxFilter(wrong, -1, (size, size), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    cy, cx = np.unravel_index(int(np.argmax(score)), score.shape)
    x0 = int(np.clip(cx - size // 2, 0, w - size))
    y0 = int(np.clip(cy - size // 2, 0, h - size))
    return x0, y0, x0 + size, y0 + size


def iou(mask: np.ndarray, truth: np.ndarray) -> float:
    union = int((mask | truth).sum())
    return float((mask & truth).sum() / union) if union else 1.0


# ------------------------------------------------------------------------------ Markdown
def markdown_html(text: str) -> str:
    """The Markdown of ``eval/tables.md`` as HTML: pipe tables, ``#`` headings and paragraphs
    (what the file holds); everything escaped."""
    out: list[str] = []
    lines = text.splitlines()
    sep = re.compile(r"^\|?\s*:?-{3,}:?\s*(\|\s*:?-{3,}:?\s*)*\|?$")

    def cells(line: str) -> list[str]:
        s = line.strip()
        s = s[1:] if s.startswith("|") else s
        s = s[:-1] if s.endswith("|") else s
        return [c.strip() for c in s.split("|")]

    i = 0
    while i < len(lines):
        line = lines[i].strip()
        if not line:
            i += 1
        elif line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")), 3) + 2
            out.append(f"<h{level}>{esc(line.lstrip('#').strip())}</h{level}>")
            i += 1
        elif line.startswith("|") and i + 1 < len(lines) and sep.match(lines[i + 1].strip()):
            head = cells(line)
            i += 2
            body = []
            while i < len(lines) and lines[i].strip().startswith("|"):
                body.append(cells(lines[i]))
                i += 1
            out.append(table(head, body, "paper"))
        else:
            para = []
            while i < len(lines) and lines[i].strip() and not lines[i].strip().startswith(
                    ("#", "|")):
                para.append(lines[i].strip())
                i += 1
            if not para:  # a lone table row without a separator
                para.append(line)
                i += 1
            out.append(f"<p>{esc(' '.join(para))}</p>")
    return "\n".join(out)


CSS = """body{font-family:system-ui,sans-serif;max-width:1280px;margin:1.5em auto;padding:0 1em;
color:#222;line-height:1.4}
h1{margin-bottom:0.2em}h2{border-bottom:2px solid #ddd;padding-bottom:0.2em;margin-top:1.8em}
table{border-collapse:collapse;font-size:13px;margin:0.6em 0}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right;vertical-align:top}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
table.stages td:last-child,table.stages th:last-child{text-align:left}
table.stages code{font-size:11px;word-break:break-all}
table.paper{font-size:15px}table.paper td,table.paper th{padding:5px 12px}
pre{background:#f6f6f6;padding:0.6em;font-size:12px;overflow-x:auto}
.note{color:#777;font-style:italic}.ok{color:#2ca02c}.bad{color:#d62728;font-weight:bold}
.verdict{font-size:20px;color:#fff;padding:3px 12px;border-radius:5px;background:#777}
.v-good{background:#2ca02c}.v-check{background:#ff7f0e}.v-bad{background:#d62728}
.row{display:flex;flex-wrap:wrap;gap:8px;align-items:flex-start}
figure{margin:0.4em 0;display:table}
figcaption{display:table-caption;caption-side:bottom;font-size:12px;color:#555}
img{max-width:100%;height:auto}
.sw{display:inline-block;width:12px;height:12px;border:1px solid #999;margin:0 3px 0 10px}
nav a{margin-right:0.8em}"""
