"""The views of a reconstructed frame: the top view against the video, the perspective view, the
frame of render.mp4 and the labelled panel strips logged to TensorBoard.

Every view of a frame needs the same few facts about the water patch, held by a :class:`PatchView`
(the Reconstructor builds it: :meth:`torchfluid.pipeline.Reconstructor.patch_view`).

The perspective view (the paper's Fig. 3) drapes the video frame over the reconstructed surface
(``render.view_shading: textured``), lit by the scene's light so that the relief shows in the
shading, with the heights exaggerated ``render.view_exaggeration`` times about the still level:
every particle is lifted with the surface above it, ``z + (e - 1) (s(x, y) - rest)``, ``s`` the
fluid's surface (as the metrics measure it, at the target columns), so the particles keep their
spacing and the waves grow ``e`` times.

>>> view = PatchView(pixel_size=1 / 16, extent=(1.0, 1.0), rest_level=0.0, radius=1 / 16)
>>> g = (torch.arange(16.0) + 0.5) / 16
>>> pts = torch.stack(torch.meshgrid(g, g, indexing="xy") + (torch.zeros(16, 16),), -1)
>>> top = render_top_view(view, torch.full((1, 16, 16), 0.5), pts.reshape(-1, 3),
...                       torch.zeros(1, 16, 16))
>>> video_frame(torch.full((1, 16, 16), 0.5), top).shape  # input | render | error, even sizes
torch.Size([3, 16, 52])
>>> top.lattice_power_db is None  # a period of 1 px: the lattice is not resolved
True
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from torchfluid.config import RenderConfig
from torchfluid.metrics import lattice_power_db
from torchfluid.render.screen_space import (
    DetailComparison,
    LightLike,
    detail_comparison,
    patch_view_camera,
    render_fluid,
)

#: The error panel of render.mp4 shows ``|reconstruction - input|`` times this (clipped at 1).
ERROR_GAIN = 4.0
#: Long side of the perspective view logged as ``frames/perspective``, pixels.
PERSPECTIVE_SIZE = 256
#: Smallest long side of one panel of a TensorBoard strip (display only): smaller panels are
#: enlarged by a whole factor (nearest pixel), pixels.
PANEL_SIZE = 256
#: Largest long side of one panel of a TensorBoard strip: larger panels are shrunk, pixels.
PANEL_MAX = 512
#: Height of the caption row above the panels of a strip, pixels.
CAPTION_HEIGHT = 22


@dataclass(frozen=True)
class PatchView:
    """The water patch as every view of it needs it.

    Attributes:
        pixel_size: metres per video pixel.
        extent: (x, y) size of the patch, metres.
        rest_level: z of the still surface.
        radius: sphere radius of a particle, metres.
        light: the light of the shading (None: overhead).
        cfg: the render settings.
    """

    pixel_size: float
    extent: tuple[float, float]
    rest_level: float
    radius: float
    light: LightLike = None
    cfg: RenderConfig = field(default_factory=RenderConfig)

    @property
    def spacing(self) -> float:
        """The particle spacing, metres (``radius / render.radius_scale``): the lattice's period."""
        return self.radius / self.cfg.radius_scale


@dataclass(frozen=True)
class TopView:
    """The top-view render of one frame and what is shown of it.

    Attributes:
        comparison: the Fig. 6 comparison (panels and PSNR / SSIM without and with detail).
        reconstruction: (1, H, W) the render shown: with the detail when ``render.detail`` is on.
        error: (1, H, W) ``|reconstruction - frame|``.
        lattice_power_db: how much more power the render shows at the particle lattice's
            frequencies than the frame (:func:`torchfluid.metrics.lattice_power_db`), dB; None
            where the lattice is finer than the pixels.
    """

    comparison: DetailComparison
    reconstruction: Tensor
    error: Tensor
    lattice_power_db: float | None = None


def render_top_view(view: PatchView, frame: Tensor, positions: Tensor, high: Tensor) -> TopView:
    """Render the fluid from above, aligned with the (1, H, W) ``frame``, and compare."""
    comparison = detail_comparison(
        frame, positions, high, pixel_size=view.pixel_size, radius=view.radius, cfg=view.cfg,
        light=view.light,
    )
    render = comparison.render
    image = render.image if view.cfg.detail else render.image_low
    reconstruction = image.mean(0, keepdim=True).to(frame)
    lattice = lattice_power_db(reconstruction, frame, view.spacing / view.pixel_size)
    return TopView(comparison, reconstruction, (reconstruction - frame).abs(), lattice)


def exaggerate(
    positions: Tensor, surface: Tensor, extent: tuple[float, float], rest_level: float,
    factor: float,
) -> Tensor:
    """Particles lifted with the surface above them: ``z + (factor - 1) (s(x, y) - rest_level)``.

    Args:
        positions: (N, 3) particle centres.
        surface: (1, ny, nx) surface heights (absolute z) on a grid of cells tiling the patch
            ``[0, ex] x [0, ey]``, each value at its cell's centre (the fluid's surface at the
            target columns: :attr:`torchfluid.pipeline.FrameResult.surface`); bilinear between
            the centres, the border cells' values beyond them.
        extent: ``(ex, ey)``, metres.
        rest_level: z of the still surface.
        factor: the vertical exaggeration (1: none).

    >>> pts = torch.tensor([[0.25, 0.5, -0.1], [0.75, 0.5, 0.05]])
    >>> surface = torch.tensor([[[0.02, 0.06]]])  # two cells of 0.5 m
    >>> lifted = exaggerate(pts, surface, (1.0, 1.0), 0.0, 3.0)
    >>> [round(z, 6) for z in lifted[:, 2].tolist()]
    [-0.06, 0.17]
    """
    if factor == 1.0:
        return positions
    gx = 2.0 * positions[:, 0] / extent[0] - 1.0
    gy = 2.0 * positions[:, 1] / extent[1] - 1.0
    grid = torch.stack((gx, gy), dim=-1)[None, None].to(surface)
    level = F.grid_sample(
        surface[None], grid, mode="bilinear", padding_mode="border", align_corners=False
    )[0, 0, 0].to(positions)
    lifted = positions.clone()
    lifted[:, 2] += (factor - 1.0) * (level - rest_level)
    return lifted


def render_perspective(
    view: PatchView, frame: Tensor, positions: Tensor, high: Tensor,
    surface: Tensor | None = None,
) -> Tensor:
    """(3, h, w) the configured perspective view of the fluid (``render.view_*``),
    :data:`PERSPECTIVE_SIZE` pixels on its long side, shaded ``render.view_shading``
    (``textured``: the frame on the surface), the heights exaggerated
    ``render.view_exaggeration`` times about the still level along ``surface`` (the fluid's
    surface heights, (1, ny, nx) over the patch, :func:`exaggerate`; None: not exaggerated)."""
    cfg = dataclasses.replace(view.cfg, shading=view.cfg.view_shading)
    height, width = frame.shape[-2:]
    scale = PERSPECTIVE_SIZE / max(height, width)
    h, w = max(8, round(height * scale)), max(8, round(width * scale))
    camera = patch_view_camera(h, w, view.extent, view.rest_level, cfg)
    factor = cfg.view_exaggeration if surface is not None else 1.0
    if surface is not None:
        positions = exaggerate(positions, surface, view.extent, view.rest_level, factor)
    out = render_fluid(
        positions, camera, cfg, radius=view.radius, frame=frame, high=high * factor,
        video_pixel_size=view.pixel_size, light=view.light,
    )
    return out.image.expand(3, -1, -1)


def video_frame(frame: Tensor, top: TopView, max_width: int | None = None) -> Tensor:
    """(3, H', W') input | reconstruction | error (x :data:`ERROR_GAIN`), 2 px white gaps, shrunk
    (area average) to at most ``max_width`` pixels wide, with H' and W' rounded up to even
    numbers (the video codecs need them).

    >>> view = PatchView(pixel_size=1 / 64, extent=(1.0, 1.0), rest_level=0.0, radius=1 / 16)
    >>> g = (torch.arange(16.0) + 0.5) / 16
    >>> pts = torch.stack(torch.meshgrid(g, g, indexing="xy") + (torch.zeros(16, 16),), -1)
    >>> top = render_top_view(view, torch.full((1, 64, 64), 0.5), pts.reshape(-1, 3),
    ...                       torch.zeros(1, 64, 64))
    >>> video_frame(torch.full((1, 64, 64), 0.5), top, max_width=100).shape  # 64 x 196 shrunk
    torch.Size([3, 32, 100])
    """
    frame = frame.detach().float().cpu().clamp(0, 1)
    recon = top.reconstruction.detach().float().cpu().clamp(0, 1)
    error = (ERROR_GAIN * top.error.detach().float().cpu()).clamp(0, 1)
    gap = torch.ones(1, frame.shape[-2], 2)
    row = torch.cat([frame, gap, recon, gap, error], dim=-1)
    if max_width is not None and row.shape[-1] > max_width:
        f = max_width / row.shape[-1]
        size = (max(2, math.floor(row.shape[-2] * f)), max(2, math.floor(row.shape[-1] * f)))
        row = F.interpolate(row[None], size=size, mode="area")[0]
        # rounding up to even sizes must not pass the cap
        row = row[..., : row.shape[-2] - row.shape[-2] % 2, : row.shape[-1] - row.shape[-1] % 2]
    row = row.expand(3, -1, -1)
    pad_h, pad_w = row.shape[-2] % 2, row.shape[-1] % 2
    return F.pad(row, (0, pad_w, 0, pad_h), value=1.0)


def display_size(x: Tensor) -> Tensor:
    """A (C, H, W) image at display size: its long side enlarged by a whole factor (nearest
    pixel) to at least :data:`PANEL_SIZE`, or shrunk (area average) to :data:`PANEL_MAX`.

    >>> display_size(torch.rand(1, 16, 8)).shape, display_size(torch.rand(3, 1024, 512)).shape
    (torch.Size([1, 256, 128]), torch.Size([3, 512, 256]))
    """
    h, w = x.shape[-2:]
    if max(h, w) < PANEL_SIZE:
        k = math.ceil(PANEL_SIZE / max(h, w))
        return x.repeat_interleave(k, dim=-2).repeat_interleave(k, dim=-1)
    if max(h, w) > PANEL_MAX:
        f = PANEL_MAX / max(h, w)
        size = (max(1, round(h * f)), max(1, round(w * f)))
        return F.interpolate(x[None], size=size, mode="area")[0]
    return x


def _caption(text: str, width: int, channels: int) -> Tensor:
    """(C, CAPTION_HEIGHT, width) black ``text`` on white, cut to fit."""
    row = np.full((CAPTION_HEIGHT, width), 255, np.uint8)
    font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1
    while text and cv2.getTextSize(text, font, scale, thickness)[0][0] > width - 6:
        text = text[:-1]
    cv2.putText(row, text, (3, CAPTION_HEIGHT - 7), font, scale, 0, thickness, cv2.LINE_AA)
    return torch.from_numpy(row).float().div(255.0).expand(channels, -1, -1)


def labelled_strip(panels: list[tuple[str, Tensor]], normalize: bool = False) -> Tensor:
    """Panels side by side at display size (:func:`display_size`), each under its caption, 4 px
    white gaps between them: the images logged under ``frames/*``.

    Args:
        panels: (caption, (C, H, W) image) pairs, C in {1, 3}, all of the same H and W.
        normalize: min-max normalize each panel on its own (height fields); otherwise the images
            are in [0, 1] and shown as they are.

    Returns:
        (C, CAPTION_HEIGHT + H', W'), C = 3 if any panel has colour.

    >>> labelled_strip([("input", torch.rand(1, 16, 16)), ("render", torch.rand(1, 16, 16))]).shape
    torch.Size([1, 278, 516])
    """
    channels = max(im.shape[0] for _, im in panels)
    columns: list[Tensor] = []
    for k, (name, image) in enumerate(panels):
        x = image.detach().float().cpu()
        if normalize:
            lo, hi = x.min(), x.max()
            x = (x - lo) / (hi - lo) if hi > lo else torch.zeros_like(x)
        x = display_size(x.clamp(0, 1)).expand(channels, -1, -1)
        if k:
            columns.append(torch.ones(channels, CAPTION_HEIGHT + x.shape[-2], 4))
        columns.append(torch.cat([_caption(name, x.shape[-1], channels), x], dim=-2))
    return torch.cat(columns, dim=-1)


def panel_strip(*images: Tensor, names: tuple[str, ...] | None = None) -> Tensor:
    """(1, H, W) fields -> one labelled display image (:func:`labelled_strip`), each panel
    min-max normalized on its own, captioned with ``names`` (default: ``1, 2, ...``).

    >>> panel_strip(torch.rand(1, 8, 8), torch.rand(1, 8, 8), names=("low", "high")).shape
    torch.Size([1, 278, 516])
    """
    names = names or tuple(str(k + 1) for k in range(len(images)))
    if len(names) != len(images):
        raise ValueError(f"{len(images)} panels but {len(names)} names")
    return labelled_strip(list(zip(names, images, strict=True)), normalize=True)
