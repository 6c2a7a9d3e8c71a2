"""Camera geometry and rotations in torch, with the semantics of the numpy modules.

Batched, differentiable, float32 or float64, CPU or CUDA. Conventions (docs/conventions.md):
``X_cam = R_cam_world @ X_world + t_cam_world``, OpenCV pinhole + 14-coefficient distortion,
pixel centres at integer coordinates, Euler angles ``R = Rz(g) @ Ry(b) @ Rx(a)``.

Cameras travel as one :class:`CameraTensors` whose fields carry a camera batch shape ``S``
(usually ``(C,)``); points ``(..., N, 3)`` broadcast their leading dims against ``S``, so
``(B, C, N, 3)`` points go with ``(C,)`` cameras and ``(B, N, 3)`` with ``cams[idx]`` for a
``(B,)`` index tensor (one camera per sample). The small 3x3 products are written as
elementwise sums, not ``matmul``, so TF32 matmul settings on a GPU cannot cost pixel accuracy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, overload

import torch
from torch import Tensor

from rig.camera import OPENCV_DIST_LENGTHS, Camera
from rig.errors import ShapeError, check_shape

#: Newton steps of :func:`undistort_normalized`. Measured in float64 over a whole 1024 px image
#: (max reprojection error after 1, 2, 3, 4 steps): the simulated studio's lenses 4e-2, 3e-7,
#: 3e-13 px, then round-off; a strong 14-coefficient lens with tilt (k1 = -0.2) 4.9, 4e-2, 2e-6,
#: 5e-13 px. The rest is margin for wider lenses; a step costs a few dozen elementwise ops.
UNDISTORT_ITERATIONS = 8


# --- helpers ---------------------------------------------------------------------------------
def _check(x: Tensor, shape: tuple, name: str) -> None:
    if not isinstance(x, Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    check_shape(x, shape, name)


#: Inner sizes up to this are summed term by term (below); larger ones as one product tensor.
_UNROLL_MAX = 4


def mat_vec(M: Tensor, v: Tensor) -> Tensor:
    """``M @ v`` for (..., n, k) x (..., k) with broadcasting: (..., n), as an elementwise sum.

    For small k the sum is written out term by term, ``M[..., 0] v_0 + M[..., 1] v_1 + ...``:
    the same additions in the same order as summing the (..., n, k) product tensor, without
    making it (measured on 2 CPU threads for (14, 1, 3, 3) x (4, 1, 6000, 3): 1.0 ms against
    9.5 ms, and 7.9 ms for ``matmul``)."""
    k = M.shape[-1]
    if k > _UNROLL_MAX:
        return (M * v.unsqueeze(-2)).sum(-1)
    out = M[..., 0] * v[..., 0:1]
    for j in range(1, k):
        out = out + M[..., j] * v[..., j:j + 1]
    return out


def mat_mul(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B`` for (..., n, k) x (..., k, m) with broadcasting: (..., n, m), as an elementwise
    sum (term by term for small k, as :func:`mat_vec`)."""
    k = A.shape[-1]
    if k > _UNROLL_MAX:
        return (A.unsqueeze(-1) * B.unsqueeze(-3)).sum(-2)
    out = A[..., :, 0:1] * B[..., 0:1, :]
    for j in range(1, k):
        out = out + A[..., :, j:j + 1] * B[..., j:j + 1, :]
    return out


def _skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices ``[v]_x``."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).unflatten(-1, (3, 3))


def _eye_like(x: Tensor) -> Tensor:
    return torch.eye(3, dtype=x.dtype, device=x.device)


# --- cameras ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LensTerms:
    """Which optional parts of the 14-coefficient lens model a projection evaluates."""

    rational: bool = True
    """k4, k5, k6: the denominator of the radial factor."""
    prism: bool = True
    """s1-s4: thin prism."""
    tilt: bool = True
    """tx, ty: the tilted sensor."""


ALL_LENS_TERMS = LensTerms()


@dataclass(eq=False)
class CameraTensors:
    """A batch of OpenCV cameras as tensors; ``S`` is the camera batch shape, usually ``(C,)``."""

    K: Tensor
    """(*S, 3, 3) intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, pixels."""
    dist: Tensor
    """(*S, 14) OpenCV distortion, zero-padded (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tx ty)."""
    R_cam_world: Tensor
    """(*S, 3, 3) rotation world -> camera."""
    t_cam_world: Tensor
    """(*S, 3) translation world -> camera, metres."""
    image_size: Tensor
    """(*S, 2) long, (width, height) pixels."""

    def __post_init__(self) -> None:
        _check(self.K, (..., 3, 3), "CameraTensors.K")
        S = tuple(self.K.shape[:-2])
        for name, tail in (("dist", (14,)), ("R_cam_world", (3, 3)), ("t_cam_world", (3,)),
                           ("image_size", (2,))):
            value = getattr(self, name)
            if not isinstance(value, Tensor) or tuple(value.shape) != S + tail:
                got = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ShapeError(f"CameraTensors.{name} must have shape {S + tail} to match K "
                                 f"{tuple(self.K.shape)}, got {got}")
        for name in ("dist", "R_cam_world", "t_cam_world"):
            value = getattr(self, name)
            if value.dtype != self.K.dtype or value.device != self.K.device:
                raise ShapeError(f"CameraTensors.{name} is {value.dtype} on {value.device}, K is "
                                 f"{self.K.dtype} on {self.K.device}; build all fields alike")
        if self.image_size.is_floating_point():
            raise ShapeError("CameraTensors.image_size must be an integer tensor")

    @property
    def shape(self) -> torch.Size:
        """The camera batch shape ``S``."""
        return self.K.shape[:-2]

    @property
    def dtype(self) -> torch.dtype:
        return self.K.dtype

    @property
    def device(self) -> torch.device:
        return self.K.device

    def lens_terms(self) -> LensTerms:
        """Which optional parts of the lens model any camera uses (a non-zero coefficient):
        the rational denominator (k4-k6), the thin prism (s1-s4), the tilt (tx, ty). The
        projection skips the others, whose arithmetic is exact with zeros (the same values).
        All of them while ``dist`` needs a gradient (a zero coefficient still has one).
        Cached until ``dist`` changes in place (its version counter)."""
        if self.dist.requires_grad:
            return ALL_LENS_TERMS
        cached = self.__dict__.get("_lens_terms")
        if cached is not None and cached[0] == self.dist._version:
            return cached[1]
        d = self.dist.detach()
        used = torch.stack([(d[..., 5:8] != 0).any(), (d[..., 8:12] != 0).any(),
                            (d[..., 12:14] != 0).any()]).tolist()  # one transfer on a GPU
        terms = LensTerms(*used)
        self.__dict__["_lens_terms"] = (self.dist._version, terms)
        return terms

    def __len__(self) -> int:
        if self.K.dim() == 2:
            raise TypeError("len() of a single camera (camera batch shape ())")
        return self.K.shape[0]

    def __getitem__(self, index) -> CameraTensors:
        """Index the camera batch: an int, a slice, or a long tensor of camera indices (e.g.
        ``(B,)`` for one camera per sample: the result has camera batch shape ``(B,)``)."""
        if isinstance(index, Tensor):
            index = index.to(self.device)
        return CameraTensors(self.K[index], self.dist[index], self.R_cam_world[index],
                             self.t_cam_world[index], self.image_size[index])

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> CameraTensors:
        """Move to ``device`` and/or cast the float fields to ``dtype`` (image_size stays long)."""
        def f(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype)
        return CameraTensors(f(self.K), f(self.dist), f(self.R_cam_world), f(self.t_cam_world),
                             self.image_size.to(device=device))


def cameras_to_tensors(cameras: Sequence[Camera], dtype: torch.dtype = torch.float32,
                       device: torch.device | str | None = None) -> CameraTensors:
    """Stack ``C`` OpenCV cameras (a list or a :class:`rig.rig.Rig`) into ``CameraTensors`` (C,).

    Raises:
        StudioError: a camera has a non-OpenCV (mrcal) lens model.
        ShapeError: no cameras, or a distortion vector of a length OpenCV does not accept.
    """
    cameras = list(cameras)
    if not cameras:
        raise ShapeError("cameras_to_tensors needs at least one camera")
    for cam in cameras:
        cam.require_opencv("cameras_to_tensors")
        if cam.dist.size not in OPENCV_DIST_LENGTHS:
            raise ShapeError(f"camera {cam.name!r}: dist has {cam.dist.size} coefficients, "
                             f"OpenCV accepts {OPENCV_DIST_LENGTHS}")

    def stack(values) -> Tensor:
        return torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in values]).to(
            device=device, dtype=dtype)

    return CameraTensors(
        K=stack(c.K for c in cameras),
        dist=stack(c.dist14 for c in cameras),
        R_cam_world=stack(c.R_cam_world for c in cameras),
        t_cam_world=stack(c.t_cam_world for c in cameras),
        image_size=torch.tensor([c.image_size for c in cameras], dtype=torch.long, device=device),
    )


def _point_batch(x: Tensor, cams: CameraTensors, name: str, width: int) -> None:
    """Check points/pixels ``(..., N, width)``: a float tensor whose batch dims broadcast
    against the camera batch shape, on the cameras' device."""
    _check(x, (..., None, width), name)
    if not isinstance(cams, CameraTensors):
        raise ShapeError(f"cams must be CameraTensors (see cameras_to_tensors), got "
                         f"{type(cams).__name__}")
    if x.device != cams.device:
        raise ShapeError(f"{name} is on {x.device} but the cameras are on {cams.device}; "
                         f"move one with .to(...)")
    try:
        torch.broadcast_shapes(x.shape[:-2], cams.shape)
    except RuntimeError:
        raise ShapeError(
            f"{name} has shape {tuple(x.shape)}: its batch dims {tuple(x.shape[:-2])} do not "
            f"broadcast against the camera batch shape {tuple(cams.shape)}; pass "
            f"(..., C, N, {width}) for C cameras, or index the cameras per sample") from None


# --- lens model ------------------------------------------------------------------------------
def _tilt(dist: Tensor) -> tuple[Tensor, ...]:
    """OpenCV's tilt matrix (lower triangular) from ``tx ty``: T00 T10 T11 T20 T21 T22."""
    ctx, stx = torch.cos(dist[..., 12]), torch.sin(dist[..., 12])
    cty, sty = torch.cos(dist[..., 13]), torch.sin(dist[..., 13])
    # proj_z(rot_y(ty) @ rot_x(tx)) @ rot_y(ty) @ rot_x(tx), multiplied out
    return ctx, -stx * sty, cty, sty, -cty * stx, cty * ctx


@overload
def _distort(xy: Tensor, dist: Tensor, jacobian: Literal[True],
             terms: LensTerms = ...) -> tuple[Tensor, Tensor]: ...
@overload
def _distort(xy: Tensor, dist: Tensor, jacobian: Literal[False],
             terms: LensTerms = ...) -> tuple[Tensor, None]: ...
def _distort(xy: Tensor, dist: Tensor, jacobian: bool,
             terms: LensTerms = ALL_LENS_TERMS) -> tuple[Tensor, Tensor | None]:
    """Distortion (..., 2) and optionally its Jacobian d xy_d / d xy (..., 2, 2).

    ``terms`` leaves out parts whose coefficients are all zero (:meth:`CameraTensors.lens_terms`):
    with zeros their arithmetic gives the same values exactly (a denominator of 1, a prism of
    +0, the identity tilt), so leaving them out only saves the work."""
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = dist[..., :12].unbind(-1)
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if terms.rational:
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = num / den
    else:
        radial = num
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    if terms.prism:
        xd = xd + r2 * (s1 + s2 * r2)
        yd = yd + r2 * (s3 + s4 * r2)
    if terms.tilt:
        T00, T10, T11, T20, T21, T22 = _tilt(dist)
        w = T20 * xd + T21 * yd + T22
        xt = T00 * xd / w
        yt = (T10 * xd + T11 * yd) / w
    else:
        xt, yt = xd, yd
    out = torch.stack([xt, yt], dim=-1)
    if not jacobian:
        return out, None
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d num / d r2
    if terms.rational:
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        dradial = (dnum * den - num * dden) / (den * den)  # d radial / d r2
    else:
        dradial = dnum
    gxx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    gxy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    gyx = gxy
    gyy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    if terms.prism:
        dpx = s1 + 2 * s2 * r2  # d prism_x / d r2
        dpy = s3 + 2 * s4 * r2
        gxx, gxy = gxx + 2 * x * dpx, gxy + 2 * y * dpx
        gyx, gyy = gyx + 2 * x * dpy, gyy + 2 * y * dpy
    if not terms.tilt:
        return out, torch.stack([gxx, gxy, gyx, gyy], dim=-1).unflatten(-1, (2, 2))
    # tilt: xt = T00 xd / w, yt = (T10 xd + T11 yd) / w
    txx, txy = (T00 - xt * T20) / w, -xt * T21 / w
    tyx, tyy = (T10 - yt * T20) / w, (T11 - yt * T21) / w
    J = torch.stack([txx * gxx + txy * gyx, txx * gxy + txy * gyy,
                     tyx * gxx + tyy * gyx, tyx * gxy + tyy * gyy], dim=-1).unflatten(-1, (2, 2))
    return out, J


def distort_normalized(xy: Tensor, dist: Tensor) -> Tensor:
    """Apply OpenCV distortion (radial, tangential, thin prism, tilt) to normalised coordinates.

    Args:
        xy: (..., 2) undistorted normalised coordinates ``(X/Z, Y/Z)``.
        dist: (..., 14) padded coefficients, broadcastable against ``xy``'s leading dims
            (e.g. (C, 1, 14) for (C, N, 2) points).
    Returns:
        (..., 2) distorted normalised coordinates (after the tilt, before K).
    """
    _check(xy, (..., 2), "xy")
    _check(dist, (..., 14), "dist")
    return _distort(xy, dist, jacobian=False)[0]


def distort_jacobian(xy: Tensor, dist: Tensor) -> Tensor:
    """Analytic Jacobian ``d distort_normalized / d xy``: (..., 2), (..., 14) -> (..., 2, 2)."""
    _check(xy, (..., 2), "xy")
    _check(dist, (..., 14), "dist")
    return _distort(xy, dist, jacobian=True)[1]


def _newton_step(xy: Tensor, xy_d: Tensor, dist: Tensor) -> Tensor:
    f, J = _distort(xy, dist, jacobian=True)
    r = f - xy_d  # (..., 2)
    a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = a * d - b * c
    dx = (d * r[..., 0] - b * r[..., 1]) / det
    dy = (a * r[..., 1] - c * r[..., 0]) / det
    return xy - torch.stack([dx, dy], dim=-1)


def undistort_normalized(xy_d: Tensor, dist: Tensor,
                         iterations: int = UNDISTORT_ITERATIONS) -> Tensor:
    """Invert :func:`distort_normalized` by Newton's method with the analytic 2x2 Jacobian.

    The first ``iterations - 1`` steps run without autograd; the last one is taken with it, so
    gradients with respect to ``xy_d`` and ``dist`` are those of the exact inverse (implicit
    function theorem: ``d xy / d xy_d = J^-1``) at the cost of one step's graph.

    Args:
        xy_d: (..., 2) distorted normalised coordinates.
        dist: (..., 14) padded coefficients, broadcastable against ``xy_d``'s leading dims.
        iterations: Newton steps, at least 1 (see ``UNDISTORT_ITERATIONS``).
    Returns:
        (..., 2) undistorted normalised coordinates. Beyond the radius where the lens model
        folds over (Jacobian singular) the result is meaningless, as with OpenCV.
    """
    _check(xy_d, (..., 2), "xy_d")
    _check(dist, (..., 14), "dist")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    shape = torch.broadcast_shapes(xy_d.shape, dist.shape[:-1] + (2,))
    xy = xy_d.detach().expand(shape)
    with torch.no_grad():
        for _ in range(iterations - 1):
            xy = _newton_step(xy, xy_d.detach(), dist.detach())
    return _newton_step(xy, xy_d, dist)


def pixels_to_normalized(uv: Tensor, K: Tensor) -> Tensor:
    """(..., 2) pixels -> (..., 2) distorted normalised coordinates; K (..., 3, 3) broadcasts."""
    y = (uv[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
    x = (uv[..., 0] - K[..., 0, 2] - K[..., 0, 1] * y) / K[..., 0, 0]
    return torch.stack([x, y], dim=-1)


def normalized_to_pixels(xy: Tensor, K: Tensor) -> Tensor:
    """(..., 2) normalised -> (..., 2) pixels ``K @ (x, y, 1)``; K (..., 3, 3) broadcasts."""
    u = K[..., 0, 0] * xy[..., 0] + K[..., 0, 1] * xy[..., 1] + K[..., 0, 2]
    v = K[..., 1, 1] * xy[..., 1] + K[..., 1, 2]
    return torch.stack([u, v], dim=-1)


# --- projection ------------------------------------------------------------------------------
def world_to_camera(X_world: Tensor, cams: CameraTensors) -> Tensor:
    """World points (..., C, N, 3) -> camera coordinates (..., C, N, 3) for cameras (C,)."""
    _point_batch(X_world, cams, "X_world", 3)
    R = cams.R_cam_world.unsqueeze(-3)  # (*S, 1, 3, 3)
    return mat_vec(R, X_world) + cams.t_cam_world.unsqueeze(-2)


def project_camera_points(X_cam: Tensor, cams: CameraTensors) -> Tensor:
    """Camera-frame points (..., C, N, 3) -> pixels (..., C, N, 2) through K and dist.

    Points with ``z <= 0`` (behind the camera) give NaN pixels, as in the numpy module; their
    gradient is zero, so mask them out of a loss rather than letting NaN reach it.
    """
    _point_batch(X_cam, cams, "X_cam", 3)
    z = X_cam[..., 2:3]
    front = z > 0
    xy = X_cam[..., :2] / torch.where(front, z, torch.ones_like(z))  # (..., C, N, 2)
    uv = normalized_to_pixels(_distort(xy, cams.dist.unsqueeze(-2), jacobian=False,
                                       terms=cams.lens_terms())[0], cams.K.unsqueeze(-3))
    return torch.where(front, uv, torch.full_like(uv, float("nan")))


def project_points(X_world: Tensor, cams: CameraTensors) -> Tensor:
    """Project world points into cameras: (..., C, N, 3) -> (..., C, N, 2) pixels.

    ``X_world``'s batch dims broadcast against the camera batch shape: (N, 3) points go into
    every camera, (B, C, N, 3) per camera and sample, (B, N, 3) with ``cams[idx]``, idx (B,).
    NaN behind the camera (see :func:`project_camera_points`).

    Where only the points need a gradient (fixed cameras: training, tracking), the backward is
    the analytic 2 x 3 Jacobian of each projection (:class:`_FixedCameraProjection`), about a
    third of the cost of autograd's backward through the lens model's elementwise ops; the
    values are the same either way.
    """
    if (torch.is_grad_enabled() and X_world.requires_grad
            and not any(x.requires_grad for x in (cams.K, cams.dist, cams.R_cam_world,
                                                  cams.t_cam_world))):
        _point_batch(X_world, cams, "X_world", 3)
        out: Tensor = _FixedCameraProjection.apply(X_world, cams.K, cams.dist,
                                                   cams.R_cam_world, cams.t_cam_world,
                                                   cams.lens_terms())
        return out
    return project_camera_points(world_to_camera(X_world, cams), cams)


class _FixedCameraProjection(torch.autograd.Function):
    """:func:`project_points` with constant cameras: the forward is the same arithmetic, the
    backward applies the transposed Jacobian

        d uv / d X_world = J_uv (1/z) [[1, 0, -x], [0, 1, -y]] R,   J_uv = [[fx, s], [0, fy]] J_dist

    (``(x, y)`` the normalised coordinates, ``J_dist`` the lens model's Jacobian) to the incoming
    pixel gradient, a few ops per point, and sums over the dims along which the points were
    broadcast. Points behind the camera get a zero gradient, as through
    :func:`project_camera_points`' ``where``."""

    @staticmethod
    def forward(ctx, X_world: Tensor, K: Tensor, dist: Tensor, R: Tensor,
                t: Tensor, terms: LensTerms) -> Tensor:
        X = mat_vec(R.unsqueeze(-3), X_world) + t.unsqueeze(-2)  # (..., C, N, 3)
        z = X[..., 2:3]
        front = z > 0
        zs = torch.where(front, z, torch.ones_like(z))
        xy = X[..., :2] / zs
        xy_d, J_d = _distort(xy, dist.unsqueeze(-2), jacobian=True, terms=terms)
        Kc = K.unsqueeze(-3)  # (*S, 1, 3, 3)
        uv = normalized_to_pixels(xy_d, Kc)
        uv = torch.where(front, uv, torch.full_like(uv, float("nan")))
        ctx.save_for_backward(J_d, xy, zs, front, Kc, R)
        ctx.points_shape = X_world.shape
        return uv

    @staticmethod
    def backward(ctx, grad_uv: Tensor
                 ) -> tuple[Tensor, None, None, None, None, None]:
        J_d, xy, zs, front, Kc, R = ctx.saved_tensors
        g = torch.where(front, grad_uv, torch.zeros_like(grad_uv))
        # g^T [[fx, s], [0, fy]], then ^T J_dist: the gradient on the normalised coordinates
        gu, gv = g[..., 0], g[..., 1]
        e0 = Kc[..., 0, 0] * gu
        e1 = Kc[..., 0, 1] * gu + Kc[..., 1, 1] * gv
        a0 = e0 * J_d[..., 0, 0] + e1 * J_d[..., 1, 0]
        a1 = e0 * J_d[..., 0, 1] + e1 * J_d[..., 1, 1]
        zi = 1.0 / zs[..., 0]
        h = torch.stack([a0 * zi, a1 * zi, -(a0 * xy[..., 0] + a1 * xy[..., 1]) * zi], dim=-1)
        grad = mat_vec(R.transpose(-1, -2).unsqueeze(-3), h)  # R^T h, (..., C, N, 3)
        return grad.sum_to_size(ctx.points_shape), None, None, None, None, None


def unproject(uv: Tensor, cams: CameraTensors,
              iterations: int = UNDISTORT_ITERATIONS) -> Tensor:
    """Pixels (..., C, N, 2) -> camera-frame ray directions (..., C, N, 3) scaled to z = 1."""
    _point_batch(uv, cams, "uv", 2)
    xy_d = pixels_to_normalized(uv, cams.K.unsqueeze(-3))
    xy = undistort_normalized(xy_d, cams.dist.unsqueeze(-2), iterations)
    return torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)


def undistort_pixels(uv: Tensor, cams: CameraTensors,
                     iterations: int = UNDISTORT_ITERATIONS) -> Tensor:
    """Distorted pixels (..., C, N, 2) -> the pixels a pinhole camera with the same K sees."""
    xy = unproject(uv, cams, iterations)[..., :2]
    return normalized_to_pixels(xy, cams.K.unsqueeze(-3))


def camera_centers(cams: CameraTensors) -> Tensor:
    """(*S, 3) camera centres in the world, ``o = -R_cam_world^T t_cam_world``."""
    return -mat_vec(cams.R_cam_world.transpose(-1, -2), cams.t_cam_world)


def rays_world(uv: Tensor, cams: CameraTensors,
               iterations: int = UNDISTORT_ITERATIONS) -> tuple[Tensor, Tensor]:
    """World rays through pixels (..., C, N, 2): origins (..., C, N, 3) (the camera centres)
    and unit directions (..., C, N, 3)."""
    d_cam = unproject(uv, cams, iterations)
    d = mat_vec(cams.R_cam_world.transpose(-1, -2).unsqueeze(-3), d_cam)  # R^T d, (..., C, N, 3)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)  # |d| >= 1: safe
    o = camera_centers(cams).unsqueeze(-2).expand_as(d)
    return o, d


def projection_matrices(cams: CameraTensors) -> Tensor:
    """(*S, 4, 4) the paper's ``E_c = [[K, 0], [0, 1]] @ [[R, t], [0, 1]] = [[K R, K t], [0, 1]]``.

    ``E_c^-1 (u, v, 1, 1)`` is the world point at depth 1 on the ray through the undistorted
    pixel (u, v); like :meth:`rig.camera.Camera.projection_matrix`, distortion is not in it.
    """
    K, R, t = cams.K, cams.R_cam_world, cams.t_cam_world
    top = torch.cat([mat_mul(K, R), mat_vec(K, t).unsqueeze(-1)], dim=-1)  # (*S, 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


# --- rotations -------------------------------------------------------------------------------
def matrix_to_euler_xyz(R: Tensor) -> Tensor:
    """Euler angles (a, b, g) with ``R = Rz(g) Ry(b) Rx(a)`` of rotations (..., 3, 3) -> (..., 3)
    (b in [-pi/2, pi/2])."""
    b = torch.asin(torch.clamp(-R[..., 2, 0], -1.0, 1.0))
    a = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    g = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([a, b, g], dim=-1)


def euler_xyz_to_matrix(angles: Tensor) -> Tensor:
    """Euler angles (..., 3) = (a, b, g) radians -> (..., 3, 3) ``Rz(g) @ Ry(b) @ Rx(a)``."""
    _check(angles, (..., 3), "angles")
    ca, cb, cg = torch.cos(angles).unbind(-1)
    sa, sb, sg = torch.sin(angles).unbind(-1)
    return torch.stack([
        cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa,
        sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa,
        -sb, cb * sa, cb * ca,
    ], dim=-1).unflatten(-1, (3, 3))


#: Below this squared angle the Rodrigues coefficients come from their Taylor series.
_SMALL_ANGLE2 = 1e-8


def axis_angle_to_matrix(rvec: Tensor) -> Tensor:
    """Axis-angle vectors (..., 3) radians -> rotation matrices (..., 3, 3).

    ``R = I + sin(t)/t [r]_x + (1 - cos t)/t^2 [r]_x^2``; smooth (and NaN-free in its gradient)
    at ``r = 0`` through the Taylor series of the coefficients in ``t^2``.
    """
    _check(rvec, (..., 3), "rvec")
    t2 = (rvec * rvec).sum(-1)[..., None, None]  # (..., 1, 1)
    small = t2 < _SMALL_ANGLE2
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, 2 * (torch.sin(t / 2) / t) ** 2)
    Kx = _skew(rvec)
    KK = rvec.unsqueeze(-1) * rvec.unsqueeze(-2) - t2 * _eye_like(rvec)  # [r]_x^2 = r r^T - t^2 I
    return _eye_like(rvec) + a * Kx + b * KK


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> axis-angle vectors (..., 3), angle in [0, pi].

    Angle ``atan2(|w|, (tr R - 1)/2)`` with ``w = vee(R - R^T)/2 = sin(t) axis``; for angles
    above 2 pi / 3 the axis comes from the symmetric part ``((R + R^T)/2 - cos t I)/(1 - cos t)``.
    Gradients are finite everywhere, exact at the identity; at exactly pi the sign of the axis
    (and so the derivative) is arbitrary, as the map itself jumps there.
    """
    _check(R, (..., 3, 3), "R")
    w = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], dim=-1)  # (..., 3)
    s2 = (w * w).sum(-1)  # (...,) sin^2 t
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)  # cos t
    one = torch.ones_like(c)
    # generic branch: w * t / sin t, with asin(s)/s = 1 + s^2/6 + 3 s^4/40 near 0
    small = s2 < 1e-6
    s = torch.sqrt(torch.where(small, one, s2))
    ratio = torch.where(small, 1 + s2 / 6 + 3 * s2 * s2 / 40, torch.atan2(s, c) / s)
    generic = w * ratio.unsqueeze(-1)
    # near pi: axis from the symmetric part (its largest-diagonal column)
    near_pi = c < -0.5
    one_minus_c = torch.where(near_pi, 1 - c, 2 * one)
    B = (0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * _eye_like(R)) \
        / one_minus_c[..., None, None]
    k = torch.diagonal(B, dim1=-2, dim2=-1).argmax(-1)  # (...,)
    col = torch.take_along_dim(B, k[..., None, None], dim=-1)[..., 0]  # (..., 3)
    n2 = torch.where(near_pi, (col * col).sum(-1), one)
    axis = col / torch.sqrt(n2).unsqueeze(-1)
    axis = axis * torch.where((axis * w).sum(-1) < 0, -one, one).unsqueeze(-1)
    theta = torch.atan2(torch.sqrt(s2.clamp_min(1e-30)), c)
    return torch.where(near_pi.unsqueeze(-1), axis * theta.unsqueeze(-1), generic)


def axis_rotation(axis: Tensor | str, angle: Tensor) -> Tensor:
    """Rotations by ``angle`` (...) radians about unit ``axis`` vectors (..., 3): (..., 3, 3).

    Rodrigues with a unit axis ``R = I + sin(a) [k]_x + (1 - cos a) [k]_x^2`` (the axis is not
    normalised: pass unit vectors); ``axis`` may also be ``'x'``, ``'y'`` or ``'z'``. The leading
    dims of ``axis`` and ``angle`` broadcast. Smooth everywhere, including ``angle = 0``.
    """
    if not isinstance(angle, Tensor) or not angle.is_floating_point():
        raise ShapeError(f"angle must be a floating-point tensor, got "
                         f"{getattr(angle, 'dtype', type(angle).__name__)}")
    if isinstance(axis, str):
        if axis not in ("x", "y", "z"):
            raise ValueError(f"axis must be 'x', 'y', 'z' or a (..., 3) tensor, got {axis!r}")
        axis = torch.eye(3, dtype=angle.dtype, device=angle.device)["xyz".index(axis)]
    _check(axis, (..., 3), "axis")
    Kx = _skew(axis)  # (..., 3, 3)
    KK = axis.unsqueeze(-1) * axis.unsqueeze(-2) - (axis * axis).sum(-1)[..., None, None] \
        * _eye_like(axis)
    s = torch.sin(angle)[..., None, None]
    versine = 2 * torch.sin(angle / 2)[..., None, None] ** 2  # 1 - cos, without cancellation
    return _eye_like(axis) + s * Kx + versine * KK
