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
from torchfluid.heightfield.pentland import configured_regularization, pentland_sfs
from torchfluid.heightfield.stage import STAGES, HeightFieldStage, ShadingStage, register_stage
from torchfluid.imaging import ImageModel, Light, check_frames, lambert_cosine_and_derivatives


def lambert_fit_sfs(
    reflectance: torch.Tensor,
    light: Light,
    iterations: int = 200,
    smoothness: float = 1e-3,
    regularization: float | None = None,
    init: torch.Tensor | None = None,
    plane: bool = True,
) -> torch.Tensor:
    """Heights (T, 1, H, W) in pixel units fitted to reflectance images (T, 1, H, W).

    Each frame is fitted alone, from its own start, so a frame's heights are the same whatever
    frames share its chunk (the fit does not converge in the directions the image cannot see,
    so where it stops there depends on every rounding on its way).

    Args:
        reflectance: ``R = n . l`` per pixel.
        light: the light.
        iterations: the most L-BFGS iterations a frame (the fit runs them out).
        smoothness: weight of the slope penalty.
        regularization: Tikhonov weight of the Pentland start (None: the frame size's).
        init: (T, 1, H, W) start heights (pixel units) instead of the Pentland solution.
        plane: the reflectance is absolute, so the frames' mean slope (a plane) can be fitted;
            with ``False`` the fitted heights' least-squares plane is removed.

    >>> lambert_fit_sfs(torch.rand(1, 1, 16, 16), Light(45.0, 45.0), iterations=3).shape
    torch.Size([1, 1, 16, 16])
    """
    check_frames(reflectance)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if init is not None and init.shape != reflectance.shape:
        raise ValueError(
            f"init {tuple(init.shape)} must have the reflectance's shape {tuple(reflectance.shape)}"
        )
    target = reflectance.detach()
    fitted = []
    for k in range(target.shape[0]):
        frame = target[k : k + 1]
        start = (
            pentland_sfs(frame, light, regularization, plane=plane) if init is None
            else init[k : k + 1].detach().to(target)
        )
        fitted.append(_fit_frame(frame, start, light, iterations, smoothness))
    z = torch.cat(fitted) if fitted else torch.zeros_like(target)
    return z if plane else remove_plane(z)


def render_misfit(
    z: torch.Tensor, target: torch.Tensor, light: Light, smoothness: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The fit's objective ``sum (n(z) . l - R)^2 + smoothness sum |grad z|^2`` of heights
    (T, 1, H, W) and its gradient with respect to ``z``, in closed form: the shading's
    derivatives, then the transpose of the central differences. No autograd graph is built.

    >>> from torchfluid.imaging import lambert_cosine
    >>> z = torch.randn(1, 1, 8, 6, dtype=torch.float64, requires_grad=True)
    >>> target, light = torch.rand(1, 1, 8, 6, dtype=torch.float64), Light(30.0, 40.0)
    >>> loss, grad = render_misfit(z.detach(), target, light, 0.1)
    >>> dx, dy = surface_gradients(z, 1.0)
    >>> auto = ((lambert_cosine(dx, dy, light) - target) ** 2).sum() + 0.1 * (dx**2 + dy**2).sum()
    >>> bool(torch.isclose(loss, auto) and torch.allclose(grad, torch.autograd.grad(auto, z)[0]))
    True
    """
    dx, dy = surface_gradients(z, 1.0)
    shading, d_dx, d_dy = lambert_cosine_and_derivatives(dx, dy, light)
    misfit = shading - target
    loss = (misfit * misfit).sum() + smoothness * (dx * dx + dy * dy).sum()
    grad = surface_gradients_transpose(
        2 * (misfit * d_dx + smoothness * dx), 2 * (misfit * d_dy + smoothness * dy)
    )
    return loss, grad


def _fit_frame(
    target: torch.Tensor, start: torch.Tensor, light: Light, iterations: int, smoothness: float
) -> torch.Tensor:
    """One frame's heights (1, 1, H, W): L-BFGS on :func:`render_misfit` from ``start``."""
    z = start.clone()
    opt = torch.optim.LBFGS(
        [z],
        lr=1.0,
        max_iter=iterations,
        history_size=10,
        line_search_fn="strong_wolfe",
        # tolerances this small never stop the fit early: it runs its iterations out
        tolerance_grad=1e-12,
        tolerance_change=1e-14,
    )

    def closure() -> torch.Tensor:
        loss, z.grad = render_misfit(z, target, light, smoothness)
        return loss

    opt.step(closure)
    return z


class LambertFit(ShadingStage):
    """:func:`lambert_fit_sfs` as a height-field stage.

    Args:
        model: the light and camera assumed (the scene's); gives the pixel size.
        height_scale: multiplier from pixel units to ``pixel_size`` metres.
        iterations: the most L-BFGS iterations a frame.
        smoothness: weight of the slope penalty.
        regularization: Tikhonov weight of the Pentland start (None: the frame size's).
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
        regularization: float | None = None,
        start: HeightFieldStage | None = None,
    ) -> None:
        super().__init__(model, height_scale)
        self.iterations = int(iterations)
        self.smoothness = float(smoothness)
        self.regularization = None if regularization is None else float(regularization)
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
    start = None
    if h.fit_start == "learned":
        start = STAGES["learned"](cfg)
        start.frame_by_frame = True  # each frame is fitted alone, so it starts alone too
    return LambertFit(
        ImageModel.from_config(cfg), height_scale=h.height_scale, iterations=h.fit_iterations,
        smoothness=h.fit_smoothness, regularization=configured_regularization(cfg), start=start,
    )
