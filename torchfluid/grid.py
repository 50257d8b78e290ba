"""The pixel grid convention and its finite differences, shared by scenes, renderer, SFS and
SPH guidance.

A frame of ``H x W`` pixels covers the water patch ``[0, W * pixel_size] x [0, H * pixel_size]``
(metres), origin at the corner of pixel ``(0, 0)``:

* column ``j`` runs along ``x``, row ``i`` along ``y``;
* pixel ``(i, j)`` is the square ``[j, j+1] x [i, i+1] * pixel_size`` and its value is the height
  at its centre ``x = (j + 0.5) * pixel_size``, ``y = (i + 0.5) * pixel_size``;
* ``z`` is height, up towards the camera, relative to the rest level (``z = 0`` is still water).

The same convention holds for every (T, 1, H, W) tensor of frames or heights in torchfluid.

Slopes of a height field on this grid come from one of two finite-difference schemes
(:func:`surface_gradients`):

* ``"central"``: central differences inside, one-sided at the border (as ``torch.gradient``).
  kornia's ``spatial_gradient`` is not used because its replicate padding halves the slope on the
  outermost pixels, which shows up as a bright or dark frame border in a rendered image.
* ``"backward"``: Tsai and Shah's stencil (:func:`backward_differences`), ``z[i, j] - z[i, j-1]``
  and ``z[i, j] - z[i-1, j]``, zero on the first row and column. An image rendered with it is
  one whose Tsai-Shah residual vanishes at the true surface.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

#: Finite-difference scheme of :func:`surface_gradients`.
Scheme = Literal["central", "backward"]


def pixel_centers(
    height: int,
    width: int,
    pixel_size: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates ``x`` (W,) and ``y`` (H,) in metres.

    >>> pixel_centers(2, 4, 0.25)[0]
    tensor([0.1250, 0.3750, 0.6250, 0.8750])
    """
    x = (torch.arange(width, device=device, dtype=dtype) + 0.5) * pixel_size
    y = (torch.arange(height, device=device, dtype=dtype) + 0.5) * pixel_size
    return x, y


def pixel_grid(
    height: int,
    width: int,
    pixel_size: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates as two (H, W) tensors ``X[i, j] = x_j``, ``Y[i, j] = y_i``.

    >>> X, Y = pixel_grid(2, 3, 0.5)
    >>> X[1].tolist(), Y[:, 2].tolist()
    ([0.25, 0.75, 1.25], [0.25, 0.75])
    """
    x, y = pixel_centers(height, width, pixel_size, device, dtype)
    Y, X = torch.meshgrid(y, x, indexing="ij")
    return X, Y


def sample_grid(
    field: torch.Tensor, x: torch.Tensor, y: torch.Tensor, pixel_size: float
) -> torch.Tensor:
    """Bilinear sample of a (T, 1, H, W) field at points ``(x, y)`` in metres.

    Points outside the patch take the value of the nearest border pixel.

    Args:
        field: (T, 1, H, W) values on the pixel grid (e.g. heights).
        x: (T, N) or (N,) x coordinates in metres (N shared by all frames if 1-D).
        y: same shape as ``x``.
        pixel_size: pixel size in metres.

    Returns:
        (T, N) samples.

    >>> f = torch.arange(4.0).view(1, 1, 1, 4).expand(1, 1, 2, 4)
    >>> sample_grid(f, torch.tensor([0.25]), torch.tensor([0.1]), 0.1)
    tensor([[2.]])
    """
    if field.ndim != 4 or field.shape[1] != 1:
        raise ValueError(f"field must have shape (T, 1, H, W), got {tuple(field.shape)}")
    if x.shape != y.shape:
        raise ValueError(
            f"x and y must have the same shape, got {tuple(x.shape)}, {tuple(y.shape)}"
        )
    t, _, h, w = field.shape
    if x.ndim == 1:
        x = x.expand(t, -1)
        y = y.expand(t, -1)
    if x.ndim != 2 or x.shape[0] != t:
        raise ValueError(f"x must have shape (N,) or (T={t}, N), got {tuple(x.shape)}")
    # align_corners=False: -1 and +1 are the outer edges of the border pixels.
    u = 2.0 * x / (w * pixel_size) - 1.0
    v = 2.0 * y / (h * pixel_size) - 1.0
    grid = torch.stack((u, v), dim=-1).unsqueeze(1).to(field.dtype)  # (T, 1, N, 2)
    out = F.grid_sample(field, grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[:, 0, 0, :]


def sample_levels(
    levels: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    level: torch.Tensor,
    cell: tuple[float, float],
) -> torch.Tensor:
    """Trilinear sample of L stacked (C, H, W) fields at points ``(x, y)`` in metres and the
    fractional level index ``level`` (0 to L - 1): bilinear across, linear between levels.

    Points outside the grid take the value of the nearest border cell, as :func:`sample_grid`.

    Args:
        levels: (L, C, H, W) values on a grid of cells ``cell = (cell_x, cell_y)`` metres.
        x, y, level: (N,) the points.
        cell: the cell size per axis, metres.

    Returns:
        (N, C) samples.

    >>> levels = torch.stack([torch.zeros(1, 2, 2), torch.ones(1, 2, 2)])  # level 0: 0, 1: 1
    >>> sample_levels(levels, torch.tensor([0.5]), torch.tensor([0.5]), torch.tensor([0.25]),
    ...               (0.5, 0.5))
    tensor([[0.2500]])
    """
    if levels.ndim != 4:
        raise ValueError(f"levels must have shape (L, C, H, W), got {tuple(levels.shape)}")
    n_levels, _, h, w = levels.shape
    # align_corners=False: -1 and +1 are the outer edges of the border cells on every axis.
    u = 2.0 * x / (w * cell[0]) - 1.0
    v = 2.0 * y / (h * cell[1]) - 1.0
    grid = torch.stack([u, v, (2.0 * level + 1.0) / n_levels - 1.0], dim=-1).to(levels.dtype)
    volume = levels.permute(1, 0, 2, 3).unsqueeze(0)  # (1, C, L, H, W)
    out = F.grid_sample(volume, grid.view(1, 1, 1, -1, 3), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out[0, :, 0, 0, :].t()


def backward_differences(
    z: torch.Tensor, pixel_size: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tsai-Shah's backward differences ``(z[i,j]-z[i,j-1], z[i,j]-z[i-1,j]) / pixel_size``.

    Both are zero on the first row and the first column, as in the original Tsai-Shah code.

    Args:
        z: (..., H, W) values on the pixel grid.
        pixel_size: grid spacing the differences are divided by.

    Returns:
        ``(dz/dx, dz/dy)``, each shaped like ``z``.

    >>> dx, dy = backward_differences(torch.tensor([[0.0, 1.0, 3.0], [0.0, 2.0, 5.0]]))
    >>> dx.tolist(), dy.tolist()
    ([[0.0, 0.0, 0.0], [0.0, 2.0, 3.0]], [[0.0, 0.0, 0.0], [0.0, 1.0, 2.0]])
    """
    dx = torch.zeros_like(z)
    dy = torch.zeros_like(z)
    dx[..., 1:, 1:] = z[..., 1:, 1:] - z[..., 1:, :-1]
    dy[..., 1:, 1:] = z[..., 1:, 1:] - z[..., :-1, 1:]
    return dx / pixel_size, dy / pixel_size


def check_heights(heights: torch.Tensor) -> None:
    """Raise TypeError/ValueError unless ``heights`` is a (B, 1, H, W) tensor with H, W >= 2."""
    if not isinstance(heights, torch.Tensor):
        raise TypeError(f"heights must be a torch.Tensor, got {type(heights).__name__}")
    if heights.ndim != 4 or heights.shape[1] != 1:
        raise ValueError(f"heights must have shape (B, 1, H, W), got {tuple(heights.shape)}")
    if heights.shape[-1] < 2 or heights.shape[-2] < 2:
        raise ValueError(f"heights need at least 2x2 pixels, got {tuple(heights.shape)}")


def surface_gradients(
    heights: torch.Tensor, pixel_size: float, scheme: Scheme = "central"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Slopes ``(dz/dx, dz/dy)`` of a height field (dimensionless), each (B, 1, H, W).

    Args:
        heights: (B, 1, H, W) heights in metres.
        pixel_size: size of a pixel in metres.
        scheme: ``"central"`` or ``"backward"`` (see the module doc).

    >>> z = torch.arange(4.0).repeat(4, 1)[None, None] * 0.01
    >>> surface_gradients(z, 0.01)[0][0, 0, 0]
    tensor([1., 1., 1., 1.])
    """
    check_heights(heights)
    if pixel_size <= 0:
        raise ValueError(f"pixel_size must be > 0, got {pixel_size}")
    if scheme == "central":
        dzdy, dzdx = torch.gradient(heights, spacing=float(pixel_size), dim=(-2, -1))
        return dzdx, dzdy
    if scheme == "backward":
        return backward_differences(heights, pixel_size)
    raise ValueError(f"scheme must be 'central' or 'backward', got {scheme!r}")


def surface_gradients_transpose(
    gx: torch.Tensor, gy: torch.Tensor, pixel_size: float = 1.0
) -> torch.Tensor:
    """The transpose of the central :func:`surface_gradients`: ``sum(dz/dx gx + dz/dy gy) =
    sum(z r)`` for every ``z``, ``r`` the result. So ``r`` is the gradient with respect to the
    heights of a function of the slopes whose gradients with respect to them are ``gx``, ``gy``.

    Args:
        gx, gy: (..., H, W), H, W >= 2.
        pixel_size: the grid spacing of the slopes.

    >>> z, gx, gy = torch.randn(3, 1, 1, 5, 4, dtype=torch.float64)
    >>> dzdx, dzdy = surface_gradients(z, 0.5)
    >>> lhs = (dzdx * gx + dzdy * gy).sum()
    >>> bool(torch.isclose(lhs, (z * surface_gradients_transpose(gx, gy, 0.5)).sum()))
    True
    """
    if gx.shape != gy.shape or gx.ndim < 2 or min(gx.shape[-2:]) < 2:
        raise ValueError(f"gx, gy must be two (..., H, W) tensors of one shape with H, W >= 2, "
                         f"got {tuple(gx.shape)} and {tuple(gy.shape)}")
    along_y = _central_transpose(gy.transpose(-1, -2)).transpose(-1, -2)
    return (_central_transpose(gx) + along_y) / float(pixel_size)


def _central_transpose(g: torch.Tensor) -> torch.Tensor:
    """Transpose of ``torch.gradient`` along the last dimension (spacing 1, one-sided ends)."""
    out = torch.zeros_like(g)
    inner = 0.5 * g[..., 1:-1]  # (z[j+1] - z[j-1]) / 2 at j = 1 .. n-2
    out[..., 2:] += inner
    out[..., :-2] -= inner
    out[..., 1] += g[..., 0]  # z[1] - z[0]
    out[..., 0] -= g[..., 0]
    out[..., -1] += g[..., -1]  # z[n-1] - z[n-2]
    out[..., -2] -= g[..., -1]
    return out


def remove_plane(z: torch.Tensor) -> torch.Tensor:
    """(T, C, H, W) fields minus each one's least-squares plane ``a + b x + c y``.

    >>> yy, xx = torch.meshgrid(torch.arange(4.0), torch.arange(5.0), indexing="ij")
    >>> bool(remove_plane((1 + 2 * xx - yy)[None, None]).abs().max() < 1e-5)
    True
    """
    if z.ndim != 4:
        raise ValueError(f"fields must be (T, C, H, W), got {tuple(z.shape)}")
    t, c, h, w = z.shape
    work = z.double() if z.dtype != torch.float64 else z
    yy, xx = torch.meshgrid(
        torch.linspace(-1, 1, h, dtype=work.dtype, device=z.device),
        torch.linspace(-1, 1, w, dtype=work.dtype, device=z.device),
        indexing="ij",
    )
    basis = torch.stack([torch.ones_like(xx), xx, yy]).reshape(3, -1)  # (3, HW)
    flat = work.reshape(t * c, -1)
    coef = torch.linalg.lstsq(basis.T, flat.T).solution  # (3, T C)
    return (flat - (basis.T @ coef).T).reshape(z.shape).to(z.dtype)
