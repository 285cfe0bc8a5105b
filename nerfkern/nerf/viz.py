"""Small visualisation helpers: PNG export, depth colouring, image grids, training curves.

Images are ``[H, W]`` (grey) or ``[H, W, 3]`` / ``[H, W, 4]`` floats in ``[0, 1]`` as numpy
arrays or torch tensors.  Plotting uses matplotlib's Agg canvas directly (never pyplot),
so it needs no display and leaves matplotlib's global state alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from nerfkern._checks import check_int, check_real

__all__ = ["to_numpy_image", "save_png", "colorize_depth", "side_by_side", "plot_training_curve"]


def to_numpy_image(img, name: str = "img") -> np.ndarray:
    """Convert an image to a float32 numpy array ``[H, W, C]`` with ``C`` in {1, 3, 4}.

    Accepts numpy arrays or torch tensors (any device; detached) of shape ``[H, W]``,
    ``[H, W, 1]``, ``[H, W, 3]`` or ``[H, W, 4]``.  ``uint8`` input is divided by 255;
    other dtypes are taken as floats in ``[0, 1]`` (values are not clipped here).
    """
    if isinstance(img, torch.Tensor):
        t = img.detach().cpu()
        arr = t.numpy() if t.dtype != torch.bfloat16 else t.float().numpy()
    elif isinstance(img, np.ndarray):
        arr = img
    else:
        raise TypeError(f"{name} must be a numpy.ndarray or torch.Tensor, got {type(img).__name__}")
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[-1] not in (1, 3, 4):
        raise ValueError(f"{name} must have shape [H, W], [H, W, 1], [H, W, 3] or [H, W, 4], got {list(arr.shape)}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must not be empty, got shape {list(arr.shape)}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_):
        raise TypeError(f"{name} must be real-valued, got dtype {arr.dtype}")
    return arr.astype(np.float32)


def save_png(path, img) -> Path:
    """Write an image to an 8-bit PNG (grey, RGB or RGBA after the channel count).

    Floats are clipped to ``[0, 1]`` and mapped to ``round(255 * x)``; NaNs become 0.
    Parent directories are created.  See :func:`to_numpy_image` for accepted inputs.

    Returns:
        The path written, as a :class:`pathlib.Path`.
    """
    from PIL import Image

    if not isinstance(path, (str, Path)):
        raise TypeError(f"path must be a str or pathlib.Path, got {type(path).__name__}")
    arr = to_numpy_image(img)
    arr = np.nan_to_num(arr, nan=0.0)
    u8 = np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)
    if u8.shape[-1] == 1:
        u8 = u8[..., 0]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(u8).save(path, format="PNG")
    return path


def colorize_depth(
    depth,
    near: float,
    far: float,
    cmap: str = "viridis",
    alpha=None,
    background: float = 1.0,
) -> np.ndarray:
    """Map a depth image to RGB with a perceptually uniform matplotlib colormap.

    ``x = clip((depth - near) / (far - near), 0, 1)`` is fed to ``cmap`` (default
    ``"viridis"``: near = dark purple, far = yellow).  Non-finite depths (no hit) get the
    grey level ``background``.  If ``alpha`` ``[H, W]`` is given, the result is blended
    onto ``background`` with it (``rgb * alpha + background * (1 - alpha)``).

    Args:
        depth: ``[H, W]`` (or ``[H, W, 1]``) numpy array or torch tensor.
        near, far: depth values mapped to the two ends of the colormap (``near < far``).
        cmap: name of a matplotlib colormap.
        alpha: optional ``[H, W]`` opacity in ``[0, 1]``.
        background: grey level in ``[0, 1]`` for misses / transparent pixels.

    Returns:
        ``[H, W, 3]`` float32 numpy array in ``[0, 1]``.
    """
    import matplotlib

    near = check_real("near", near, finite=True)
    far = check_real("far", far, finite=True)
    background = check_real("background", background, finite=True)
    if not near < far:
        raise ValueError(f"near must be smaller than far, got near={near}, far={far}")
    d = to_numpy_image(depth, "depth")
    if d.shape[-1] != 1:
        raise ValueError(f"depth must have shape [H, W] or [H, W, 1], got {list(d.shape)}")
    d = d[..., 0].astype(np.float64)
    try:
        colormap = matplotlib.colormaps[cmap]
    except (KeyError, TypeError) as exc:
        raise ValueError(f"cmap {cmap!r} is not a known matplotlib colormap") from exc
    finite = np.isfinite(d)
    x = np.clip((np.where(finite, d, near) - near) / (far - near), 0.0, 1.0)
    rgb = colormap(x)[..., :3]
    rgb = np.where(finite[..., None], rgb, float(background))
    if alpha is not None:
        a = to_numpy_image(alpha, "alpha")
        if a.shape != d.shape + (1,):
            raise ValueError(f"alpha must have shape {list(d.shape)}, got {list(a.shape[:2])}")
        a = np.clip(a.astype(np.float64), 0.0, 1.0)
        rgb = rgb * a + float(background) * (1.0 - a)
    return rgb.astype(np.float32)


def side_by_side(*images, gap: int = 4, gap_value: float = 1.0) -> np.ndarray:
    """Concatenate images horizontally with a ``gap``-pixel separator.

    Grey images are repeated to RGB and alpha channels dropped (composite RGBA yourself
    first).  Images shorter than the tallest are padded at the bottom with ``gap_value``.

    Args:
        *images: one or more images accepted by :func:`to_numpy_image`.
        gap: separator width in pixels (>= 0).
        gap_value: grey level of the separator and padding.

    Returns:
        ``[max H, sum W + gap * (n - 1), 3]`` float32 numpy array.
    """
    if not images:
        raise ValueError("side_by_side needs at least one image")
    gap = check_int("gap", gap, ge=0)
    gap_value = check_real("gap_value", gap_value)
    arrs = []
    for k, img in enumerate(images):
        a = to_numpy_image(img, f"images[{k}]")
        if a.shape[-1] == 1:
            a = np.repeat(a, 3, axis=-1)
        arrs.append(a[..., :3])
    height = max(a.shape[0] for a in arrs)
    width = sum(a.shape[1] for a in arrs) + gap * (len(arrs) - 1)
    out = np.full((height, width, 3), float(gap_value), dtype=np.float32)
    x = 0
    for a in arrs:
        out[: a.shape[0], x : x + a.shape[1]] = a
        x += a.shape[1] + gap
    return out


def _as_1d(values, name: str) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a sequence of numbers") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {list(arr.shape)}")
    return arr


def plot_training_curve(
    path,
    steps: Sequence[float],
    loss: Sequence[float],
    psnr: Optional[Sequence[float]] = None,
    val_steps: Optional[Sequence[float]] = None,
    val_psnr: Optional[Sequence[float]] = None,
    title: Optional[str] = None,
    dpi: int = 100,
) -> Path:
    """Plot training loss (log scale) and PSNR against the step and save it to ``path``.

    Left panel: ``loss`` vs ``steps``.  Right panel (when ``psnr`` or ``val_psnr`` is
    given): training ``psnr`` vs ``steps`` and/or ``val_psnr`` vs ``val_steps`` (markers).
    The file format follows the extension of ``path`` (e.g. ``.png``, ``.pdf``).

    Args:
        path: output file; parent directories are created.
        steps, loss: equal-length 1-D sequences (lists, arrays or tensors).
        psnr: optional training PSNR per step (same length as ``steps``).
        val_steps, val_psnr: optional validation points (given together, same length).
        title: optional figure title.
        dpi: output resolution.

    Returns:
        The path written.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not isinstance(path, (str, Path)):
        raise TypeError(f"path must be a str or pathlib.Path, got {type(path).__name__}")
    s = _as_1d(steps, "steps")
    lo = _as_1d(loss, "loss")
    if len(s) != len(lo):
        raise ValueError(f"steps and loss must have the same length, got {len(s)} and {len(lo)}")
    ps = None
    if psnr is not None:
        ps = _as_1d(psnr, "psnr")
        if len(ps) != len(s):
            raise ValueError(f"psnr must have the same length as steps ({len(s)}), got {len(ps)}")
    if (val_steps is None) != (val_psnr is None):
        raise ValueError("val_steps and val_psnr must be given together")
    vs = vp = None
    if val_steps is not None:
        vs, vp = _as_1d(val_steps, "val_steps"), _as_1d(val_psnr, "val_psnr")
        if len(vs) != len(vp):
            raise ValueError(f"val_steps and val_psnr must have the same length, got {len(vs)} and {len(vp)}")
    dpi = check_int("dpi", dpi, ge=1)
    if title is not None and not isinstance(title, str):
        raise TypeError(f"title must be a str or None, got {type(title).__name__}")

    two = ps is not None or vp is not None
    fig = Figure(figsize=(10 if two else 5, 3.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2 if two else 1, squeeze=False)[0]
    ax = axes[0]
    ax.plot(s, lo, lw=1.0, color="tab:blue")
    if len(lo) and np.all(lo[np.isfinite(lo)] > 0):
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(True, alpha=0.3)
    if two:
        ax = axes[1]
        if ps is not None:
            ax.plot(s, ps, lw=1.0, color="tab:orange", label="train")
        if vp is not None:
            ax.plot(vs, vp, "o-", ms=3, color="tab:green", label="val")
        ax.set_xlabel("step")
        ax.set_ylabel("PSNR (dB)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
