"""Argument checks of the deepcap layers and losses: a tensor's shape, kind, device and dtype,
and a batch size, each failure a :class:`rig.errors.ShapeError` naming the argument."""

from __future__ import annotations

from torch import Tensor

from rig.errors import ShapeError, check_shape


def check_tensor(x, shape: tuple, name: str, *, floating: bool = True,
                 like: Tensor | None = None) -> Tensor:
    """Raise :class:`ShapeError` unless ``x`` is a tensor of ``shape`` (``rig.errors.check_shape``
    syntax: ints, ``None`` for any size, a leading ``...``); floating point unless
    ``floating=False`` (then integer or bool); with ``like``, on its device (and of its dtype when
    floating). Returns ``x``."""
    if not isinstance(x, Tensor):
        raise ShapeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise ShapeError(f"{name} must be a floating-point tensor, got {x.dtype}")
    if not floating and x.is_floating_point():
        raise ShapeError(f"{name} must be an integer or bool tensor, got {x.dtype}")
    check_shape(x, shape, name)
    if like is not None:
        if x.device != like.device:
            raise ShapeError(f"{name} is on {x.device}, expected {like.device} (move it with "
                             f".to(...))")
        if floating and x.dtype != like.dtype:
            raise ShapeError(f"{name} is {x.dtype}, expected {like.dtype} (the character's "
                             f"dtype; cast with .to(dtype))")
    return x


def check_batch(name: str, x: Tensor, batch: int, dim: int = 0) -> None:
    """Raise :class:`ShapeError` unless ``x.shape[dim] == batch``."""
    if x.shape[dim] != batch:
        raise ShapeError(f"{name} has {x.shape[dim]} entries along dim {dim}, expected {batch} "
                         f"(shape {tuple(x.shape)})")
