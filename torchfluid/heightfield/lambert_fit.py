"""Shape from shading by fitting the differentiable Lambertian renderer to the image.

Minimizes, over the heights ``z`` (pixel units) of each frame,

    sum (n(z) . l - R)^2 + smoothness * sum |grad z|^2

with L-BFGS (strong Wolfe line search), where ``n(z) . l`` is exactly the renderer's shading
(:func:`torchfluid.imaging.lambert_cosine` on the central differences of
:func:`torchfluid.grid.surface_gradients`) and ``R`` the
reflectance of the image. It starts from the linear solution of
:func:`~torchfluid.heightfield.pentland.pentland_sfs` and so keeps its strengths (oblique light)
while removing its first-order error on steep waves; with ``heightfield.fit_start: learned`` it
starts from the learned stage's heights instead (learned + render-fit refinement).
Near-overhead light stays hard: there the image fixes ``|grad z|`` far better than its sign.
"""

from __future__ import annotations

import torch

from torchfluid.config import Config
from torchfluid.grid import remove_plane, surface_gradients, surface_gradients_transpose
from torchfluid.heightfield.pentland import pentland_sfs
from torchfluid.heightfield.stage import STAGES, HeightFieldStage, ShadingStage, register_stage
from torchfluid.imaging import ImageModel, Light, check_frames, lambert_cosine_and_derivatives


def lambert_fit_sfs(
    reflectance: torch.Tensor,
    light: Light,
    iterations: int = 200,
    smoothness: float = 1e-3,
    regularization: float = 0.002,
    init: torch.Tensor | None = None,
    plane: bool = True,
) -> torch.Tensor:
    """Heights (T, 1, H, W) in pixel units fitted to reflectance images (T, 1, H, W).

    Each frame is fitted alone, so a frame's heights do not depend on the frames beside it in
    a chunk.

    Args:
        reflectance: ``R = n . l`` per pixel.
        light: the light.
        iterations: L-BFGS iterations per frame.
        smoothness: weight of the slope penalty.
        regularization: Tikhonov weight of the Pentland start.
        init: start heights (pixel units) instead of the Pentland solution.
        plane: the reflectance is absolute, so the frames' mean slope (a plane) can be fitted;
            with ``False`` the fitted heights' least-squares plane is removed.

    >>> lambert_fit_sfs(torch.rand(1, 1, 16, 16), Light(45.0, 45.0), iterations=3).shape
    torch.Size([1, 1, 16, 16])
    """
    check_frames(reflectance)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    target = reflectance.detach()
    start = (
        pentland_sfs(target, light, regularization, plane=plane) if init is None
        else init.detach()
    )
    z = torch.cat([
        _fit_frame(target[k : k + 1], start[k : k + 1], light, iterations, smoothness)
        for k in range(target.shape[0])
    ])
    return z if plane else remove_plane(z)


def _fit_frame(
    target: torch.Tensor, start: torch.Tensor, light: Light, iterations: int, smoothness: float
) -> torch.Tensor:
    """One frame's heights (1, 1, H, W): L-BFGS on the render misfit from ``start``.

    The gradient is written out (the chain rule through the shading, then the transpose of the
    central differences), so an evaluation builds no autograd graph.
    """
    z = start.clone()
    opt = torch.optim.LBFGS(
        [z],
        lr=1.0,
        max_iter=iterations,
        history_size=10,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-14,
    )

    def closure() -> torch.Tensor:
        dx, dy = surface_gradients(z, 1.0)
        shading, d_dx, d_dy = lambert_cosine_and_derivatives(dx, dy, light)
        misfit = shading - target
        loss = (misfit * misfit).sum() + smoothness * (dx * dx + dy * dy).sum()
        z.grad = surface_gradients_transpose(
            2 * (misfit * d_dx + smoothness * dx), 2 * (misfit * d_dy + smoothness * dy)
        )
        return loss

    opt.step(closure)
    return z


class LambertFit(ShadingStage):
    """:func:`lambert_fit_sfs` as a height-field stage.

    Args:
        model: the light and camera assumed (the scene's); gives the pixel size.
        height_scale: multiplier from pixel units to ``pixel_size`` metres.
        iterations: L-BFGS iterations per frame.
        smoothness: weight of the slope penalty.
        regularization: Tikhonov weight of the Pentland start.
        start: a stage whose :meth:`~torchfluid.heightfield.stage.HeightFieldStage.estimate`
            gives the start heights (pixel units), or None for the Pentland start.

    >>> stage = LambertFit(ImageModel(Light(45.0, 45.0), 0.01), iterations=3)
    >>> stage(torch.rand(1, 1, 16, 16)).shape
    torch.Size([1, 1, 16, 16])
    """

    def __init__(
        self,
        model: ImageModel,
        *,
        height_scale: float = 1.0,
        iterations: int = 200,
        smoothness: float = 1e-3,
        regularization: float = 0.002,
        start: HeightFieldStage | None = None,
    ) -> None:
        super().__init__(model, height_scale)
        self.iterations = int(iterations)
        self.smoothness = float(smoothness)
        self.regularization = float(regularization)
        self.start = start

    def estimate(self, frames: torch.Tensor) -> torch.Tensor:
        e = self.model.reflectance(frames)
        init = None
        if self.start is not None:
            with torch.no_grad():
                init = self.start.estimate(frames)
        return lambert_fit_sfs(
            e, self.model.light, self.iterations, self.smoothness, self.regularization, init,
            plane=self.model.absolute,
        )

    def extra_repr(self) -> str:
        return (
            f"iterations={self.iterations}, smoothness={self.smoothness:g}, "
            + super().extra_repr()
        )


@register_stage("lambert_fit")
def _build_lambert_fit(cfg: Config) -> LambertFit:
    h = cfg.heightfield
    start = STAGES["learned"](cfg) if h.fit_start == "learned" else None
    return LambertFit(
        ImageModel.from_config(cfg), height_scale=h.height_scale, iterations=h.fit_iterations,
        smoothness=h.fit_smoothness, regularization=h.regularization, start=start,
    )
