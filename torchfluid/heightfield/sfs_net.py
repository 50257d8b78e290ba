"""The learned stage's architecture: a small U-Net that corrects a linear (Wiener) inverse of the
shading, and a light estimator.

Frames ``I`` (B, K, H, W) in [0, 1] (K consecutive frames, the middle one reconstructed) become
heights (B, 1, H, W) in pixel units in four steps:

1. **Exposure out.** Each frame is divided by its mean, ``x = I / mean(I) - 1``: the relative
   contrast, blind to the exposure and (for a dark ambient) the albedo.
2. **Canonical light.** The image is flipped in x and/or y (exact symmetries of the renderer) so
   that the light's tilt lies in [0, 90] deg; the output is flipped back.
3. **Linear inverse.** To first order in the slopes the contrast is a linear filter of the
   heights (:mod:`torchfluid.heightfield.pentland`); its Wiener inverse with a fixed noise level
   ``prior_eps``, ``w = conj(G) e_hat / (|G|^2 + prior_eps)``, integrates over the whole frame at
   the cost of two FFTs, and stays bounded as the light goes overhead (``G -> 0``).
4. **Correction.** A U-Net on the contrast, its normalized copy and ``w / std(w)``, FiLM-conditioned
   on the light and the two scales, returns ``u``; the heights are ``std(w) exp(c) (w / std(w) +
   u)`` with a per-frame log-scale ``c`` from the network's bottleneck. With ``u = c = 0`` (the
   initialization) the network is the Wiener inverse.

The light estimator (:class:`LightHead`) sees the contrast alone and returns the light's axis
(the tilt modulo 180 deg, as ``(cos 2 tau, sin 2 tau)``), its slant and a sign: the image of
heights ``z`` under the light ``(lx, ly, lz)`` is exactly the image of ``-z`` under
``(-lx, -ly, lz)`` (Lambert and Blinn-Phong alike), so only the shape of the waves (crests sharper
than troughs) tells the two apart. The sign reads that cue poorly (near chance on the training
families); the learned stage keeps it only as its first guess and takes the side from the
skewness of the heights (:func:`torchfluid.heightfield.learned.crest_side`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class LightEstimate(NamedTuple):
    """The light head's output per frame.

    Attributes:
        axis: (B, 2) ``(cos 2 tau, sin 2 tau)``-like vector (any length).
        slant: (B,) slant, radians.
        sign_logit: (B,) > 0: the tilt is the axis angle ``atan2(axis) / 2``; < 0: plus 180 deg.
    """

    axis: torch.Tensor
    slant: torch.Tensor
    sign_logit: torch.Tensor

    def direction(self) -> torch.Tensor:
        """(B, 3) unit vectors towards the light."""
        tilt = 0.5 * torch.atan2(self.axis[:, 1], self.axis[:, 0])
        tilt = tilt + math.pi * (self.sign_logit < 0).to(tilt.dtype)
        return light_vector(tilt, self.slant)

    def pooled(self) -> LightEstimate:
        """One estimate for all B frames (the light of a video does not change): the mean axis
        and slant and the summed sign evidence, repeated B times."""
        b = self.axis.shape[0]
        return LightEstimate(
            self.axis.mean(0, keepdim=True).expand(b, 2),
            self.slant.mean(0, keepdim=True).expand(b),
            self.sign_logit.sum(0, keepdim=True).expand(b),
        )


def light_vector(tilt: torch.Tensor, slant: torch.Tensor) -> torch.Tensor:
    """(B, 3) ``(cos tau sin sigma, sin tau sin sigma, cos sigma)`` from radians.

    >>> light_vector(torch.tensor([0.0]), torch.tensor([math.pi / 2])).round(decimals=4) + 0.0
    tensor([[1., 0., 0.]])
    """
    s = torch.sin(slant)
    return torch.stack([torch.cos(tilt) * s, torch.sin(tilt) * s, torch.cos(slant)], dim=-1)


def relative_contrast(frames: torch.Tensor) -> torch.Tensor:
    """``I / mean(I) - 1`` per frame (mean over H, W), the mean kept off 0.

    >>> relative_contrast(torch.tensor([[[[0.2, 0.6]]]]))
    tensor([[[[-0.5000,  0.5000]]]])
    """
    mean = frames.mean(dim=(-2, -1), keepdim=True).clamp(min=1e-3)
    return frames / mean - 1.0


def wiener_heights(
    contrast: torch.Tensor, light: torch.Tensor, eps: float, pad: float = 0.5
) -> torch.Tensor:
    """The linear inverse ``conj(G) e_hat / (|G|^2 + eps)`` of (B, 1, H, W) relative contrast
    under per-frame lights (B, 3); heights in pixel units, zero-padded by ``pad`` of the size.

    ``e = cos(sigma) x`` is the reflectance's deviation from its mean under a level surface, and
    ``G = -i sin(sigma) (cos tau sin kx + sin tau sin ky)`` the transfer of the central-difference
    slopes to it (as in :func:`~torchfluid.heightfield.pentland.pentland_sfs`).

    >>> light = torch.tensor([[math.sqrt(0.5), 0.0, math.sqrt(0.5)]])
    >>> wiener_heights(torch.zeros(1, 1, 8, 8), light, 1e-3).abs().max().item()
    0.0
    """
    b, _, h, w = contrast.shape
    hp, wp = h + 2 * int(round(pad * h / 2)), w + 2 * int(round(pad * w / 2))
    lx, ly, lz = light[:, 0], light[:, 1], light[:, 2]
    e = contrast * lz.view(b, 1, 1, 1)
    e = e - e.mean(dim=(-2, -1), keepdim=True)
    e = F.pad(e, (0, wp - w, 0, hp - h))
    ky = 2 * math.pi * torch.fft.fftfreq(hp, device=e.device, dtype=e.dtype)
    kx = 2 * math.pi * torch.fft.rfftfreq(wp, device=e.device, dtype=e.dtype)
    g = -(lx.view(b, 1, 1, 1) * torch.sin(kx).view(1, 1, 1, -1)
          + ly.view(b, 1, 1, 1) * torch.sin(ky).view(1, 1, -1, 1))
    z_hat = (-1j * g) * torch.fft.rfft2(e) / (g * g + eps)
    z = torch.fft.irfft2(z_hat, s=(hp, wp))[..., :h, :w]
    return z - z.mean(dim=(-2, -1), keepdim=True)


#: Immerkaer's (1996) noise mask: the difference of two Laplacians, blind to linear shading.
_NOISE_MASK = ((1.0, -2.0, 1.0), (-2.0, 4.0, -2.0), (1.0, -2.0, 1.0))


def noise_level(image: torch.Tensor) -> torch.Tensor:
    """(B,) std of white noise in (B, 1, H, W) images (Immerkaer's estimate, as
    :func:`torchfluid.heightfield.quality.noise_sigma`).

    >>> g = torch.Generator().manual_seed(0)
    >>> [round(float(s), 2) for s in noise_level(0.03 * torch.randn(2, 1, 64, 64, generator=g))]
    [0.03, 0.03]
    """
    mask = image.new_tensor(_NOISE_MASK).view(1, 1, 3, 3)
    response = F.conv2d(image, mask)
    return math.sqrt(math.pi / 2) / 6 * response.abs().mean(dim=(1, 2, 3))


def canonical_flips(light: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) booleans: flip x where ``lx < 0``, flip y where ``ly < 0`` (tilt into [0, 90] deg)."""
    return light[:, 0] < 0, light[:, 1] < 0


def apply_flips(t: torch.Tensor, flip_x: torch.Tensor, flip_y: torch.Tensor) -> torch.Tensor:
    """Flip (B, C, H, W) ``t`` per sample in x (W) and y (H); an involution."""
    if bool(flip_x.any()):
        t = torch.where(flip_x.view(-1, 1, 1, 1), t.flip(-1), t)
    if bool(flip_y.any()):
        t = torch.where(flip_y.view(-1, 1, 1, 1), t.flip(-2), t)
    return t


class _Film(nn.Module):
    """Per-channel scale and shift from a conditioning vector: ``f * (1 + g) + b``."""

    def __init__(self, cond: int, channels: int) -> None:
        super().__init__()
        self.lin = nn.Linear(cond, 2 * channels)
        nn.init.zeros_(self.lin.weight)
        nn.init.zeros_(self.lin.bias)

    def forward(self, f: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        g, b = self.lin(cond).chunk(2, dim=1)
        return f * (1 + g[:, :, None, None]) + b[:, :, None, None]


#: Orientation bins (over 180 deg) and radial bands (cycles per pixel) of the light head's
#: spectral features.
SPECTRUM_ANGLES = 12
SPECTRUM_BANDS = (1 / 64, 1 / 16, 1 / 6, 0.75)


def orientation_spectrum(image: torch.Tensor) -> torch.Tensor:
    """(B, A * R) log power of (B, H, W) ``image`` in ``SPECTRUM_ANGLES`` orientation bins times
    the radial bands of ``SPECTRUM_BANDS``, minus its mean over the bins (amplitude-free).

    Under an oblique light the contrast is the heights' slope along the light, so its power
    gathers at wave vectors along the light's axis: the orientation where it peaks is the axis
    (for waves running every way).

    >>> orientation_spectrum(torch.rand(2, 16, 16)).shape
    torch.Size([2, 36])
    """
    b, h, w = image.shape
    power = torch.fft.rfft2(image - image.mean(dim=(-2, -1), keepdim=True)).abs() ** 2
    ky = torch.fft.fftfreq(h, device=image.device, dtype=image.dtype)[:, None]
    kx = torch.fft.rfftfreq(w, device=image.device, dtype=image.dtype)[None, :]
    angle = torch.remainder(torch.atan2(ky, kx.expand_as(ky + kx)), math.pi)
    a_bin = (angle / math.pi * SPECTRUM_ANGLES).long().clamp(max=SPECTRUM_ANGLES - 1)
    radius = torch.sqrt(kx * kx + ky * ky)
    r_bin = torch.bucketize(radius, radius.new_tensor(SPECTRUM_BANDS)) - 1
    valid = (r_bin >= 0) & (r_bin < len(SPECTRUM_BANDS) - 1)
    n_bins = SPECTRUM_ANGLES * (len(SPECTRUM_BANDS) - 1)
    index = (r_bin.clamp(min=0) * SPECTRUM_ANGLES + a_bin)[valid]
    sums = torch.zeros(b, n_bins, dtype=image.dtype, device=image.device)
    sums = sums.index_add(1, index, power[:, valid])
    counts = torch.zeros(n_bins, dtype=image.dtype, device=image.device)
    counts = counts.index_add(0, index, torch.ones_like(index, dtype=image.dtype))
    logp = torch.log(sums / counts.clamp(min=1) + 1e-12)
    return logp - logp.mean(dim=1, keepdim=True)


class LightHead(nn.Module):
    """Light axis, slant and sign from (B, K, H, W) relative contrast: strided convolutions with
    mean and std pooling, and the orientation spectrum of the middle frame
    (:func:`orientation_spectrum`), into an MLP.

    Args:
        frames: K, the frames seen at once.
        width: channels of the first convolution (doubling twice).
    """

    def __init__(self, frames: int = 1, width: int = 16) -> None:
        super().__init__()
        c = [width, 2 * width, 3 * width, 4 * width]
        self.convs = nn.ModuleList([
            nn.Conv2d(frames, c[0], 3, stride=2, padding=1),
            nn.Conv2d(c[0], c[1], 3, stride=2, padding=1),
            nn.Conv2d(c[1], c[2], 3, stride=2, padding=1),
            nn.Conv2d(c[2], c[3], 3, stride=1, padding=1),
        ])
        spectrum = SPECTRUM_ANGLES * (len(SPECTRUM_BANDS) - 1)
        self.mlp = nn.Sequential(nn.Linear(2 * c[3] + spectrum + 1, 96), nn.ReLU(),
                                 nn.Linear(96, 4))

    def forward(self, contrast: torch.Tensor) -> LightEstimate:
        std = contrast.std(dim=(-2, -1)).mean(dim=1, keepdim=True).clamp(min=1e-4)
        f = contrast / std[:, :, None, None]
        spectrum = orientation_spectrum(f[:, f.shape[1] // 2])
        for conv in self.convs:
            f = F.relu(conv(f))
        pooled = torch.cat([f.mean(dim=(-2, -1)), f.std(dim=(-2, -1)), spectrum,
                            torch.log(std)], dim=1)
        out = self.mlp(pooled)
        slant = 0.5 * math.pi * torch.sigmoid(out[:, 2])
        return LightEstimate(out[:, :2], slant, out[:, 3])


class SFSUNet(nn.Module):
    """Frames and a light -> heights in pixel units, with a light estimator (see the module doc).

    Fully convolutional: any frame size (frames are reflect-padded to a multiple of
    ``2 ** len(widths)`` inside).

    Args:
        widths: channels per U-Net level; level 0 runs at half resolution (a 2x2
            pixel-unshuffle stem), each next one at half the previous.
        frames: K consecutive frames in, the middle one reconstructed (odd).
        prior_eps: noise level of the Wiener inverse.
        prior_pad: zero padding of the Wiener FFT, as a fraction of the frame size.
        light_width: first-layer channels of the light head (0: no light head).
        noise_input: also condition on the frame's noise level relative to its contrast
            (Immerkaer's estimate), so that the correction can smooth a noisy frame and leave a
            clean one sharp.

    >>> net = SFSUNet(widths=(8, 16))
    >>> frames = torch.rand(2, 1, 20, 24)
    >>> light = torch.tensor([[0.5, 0.5, math.sqrt(0.5)]]).expand(2, 3)
    >>> net.heights(frames, light).shape, net.estimate_light(frames).direction().shape
    (torch.Size([2, 1, 20, 24]), torch.Size([2, 3]))
    """

    takes_light = True
    #: Each frame is read relative to its mean brightness, so the heights have no mean slope:
    #: :class:`~torchfluid.heightfield.learned.LearnedStage` adds the plane in a walled tank
    #: where the camera is known.
    relative_brightness = True

    def __init__(
        self,
        widths: tuple[int, ...] | list[int] = (16, 32, 48, 64),
        frames: int = 1,
        prior_eps: float = 1e-3,
        prior_pad: float = 0.5,
        light_width: int = 16,
        noise_input: bool = False,
    ) -> None:
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if len(widths) < 1 or min(widths) < 1:
            raise ValueError(f"widths must be positive channel counts, got {widths}")
        if frames < 1 or frames % 2 == 0:
            raise ValueError(f"frames must be odd and >= 1, got {frames}")
        if not prior_eps > 0:
            raise ValueError(f"prior_eps must be > 0, got {prior_eps}")
        self.widths = widths
        self.frames = int(frames)
        self.prior_eps = float(prior_eps)
        self.prior_pad = float(prior_pad)
        self.noise_input = bool(noise_input)
        c_in = 4 * (self.frames + 2)
        cond = 6 if self.noise_input else 5
        self.cond = nn.Sequential(nn.Linear(cond, 32), nn.ReLU())
        self.enc = nn.ModuleList()
        self.enc_film = nn.ModuleList()
        prev = c_in
        for i, w in enumerate(widths):
            convs = [nn.Conv2d(prev, w, 3, padding=1)]
            if i > 0:
                convs.append(nn.Conv2d(w, w, 3, padding=1))
            self.enc.append(nn.ModuleList(convs))
            self.enc_film.append(_Film(32, w))
            prev = w
        self.dec = nn.ModuleList()
        for w in reversed(widths[:-1]):
            self.dec.append(nn.Conv2d(prev + w, w, 3, padding=1))
            prev = w
        self.out = nn.Conv2d(prev, 4, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.scale = nn.Linear(widths[-1] + 32, 1)
        nn.init.zeros_(self.scale.weight)
        nn.init.zeros_(self.scale.bias)
        self.light_head = LightHead(self.frames, light_width) if light_width > 0 else None

    # ------------------------------------------------------------------ parts

    def estimate_light(self, frames: torch.Tensor) -> LightEstimate:
        """The light head's estimate for (B, K, H, W) frames in [0, 1].

        Raises:
            RuntimeError: the network was built without a light head.
        """
        if self.light_head is None:
            raise RuntimeError("this network has no light head (light_width = 0)")
        return self.light_head(relative_contrast(frames))

    def heights(self, frames: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
        """Heights (B, 1, H, W), pixel units, of the middle frame of (B, K, H, W) frames under the
        lights (B, 3) (unit vectors towards the light)."""
        shape, log_scale = self.shape_and_scale(frames, light)
        return torch.exp(log_scale).view(-1, 1, 1, 1) * shape

    def shape_and_scale(
        self, frames: torch.Tensor, light: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The heights as a shape of order one, ``w / std(w) + u`` (B, 1, H, W), and their
        log-scale ``log std(w) + c`` (B,): :meth:`heights` is ``exp(log_scale) * shape``."""
        b, k, h, w = frames.shape
        if k != self.frames:
            raise ValueError(f"the network takes {self.frames} frames at once, got {k}")
        light = light.to(frames.dtype)
        flip_x, flip_y = canonical_flips(light)
        canon = torch.stack([light[:, 0].abs(), light[:, 1].abs(), light[:, 2]], dim=1)
        x = apply_flips(relative_contrast(frames), flip_x, flip_y)
        mid = x[:, k // 2 : k // 2 + 1]
        prior = wiener_heights(mid, canon, self.prior_eps, self.prior_pad)
        s_w = prior.std(dim=(-2, -1), keepdim=True).clamp(min=1e-6)
        s_x = mid.std(dim=(-2, -1), keepdim=True).clamp(min=1e-6)
        features = [canon, torch.log(s_x).view(b, 1), torch.log(s_w).view(b, 1)]
        if self.noise_input:
            features.append(torch.log(noise_level(mid) / s_x.view(b) + 1e-3).view(b, 1))
        cond = self.cond(torch.cat(features, dim=1))
        inp = torch.cat([x, mid / s_x, prior / s_w], dim=1)
        unit = 2 ** len(self.widths)
        ph, pw = (-h) % unit, (-w) % unit
        if ph or pw:
            inp = F.pad(inp, (0, pw, 0, ph), mode="reflect" if min(h, w) > max(ph, pw) else
                        "replicate")
        f = F.pixel_unshuffle(inp, 2)
        skips = []
        for i, (convs, film) in enumerate(zip(self.enc, self.enc_film, strict=True)):
            if i:
                f = F.avg_pool2d(f, 2)
            for j, conv in enumerate(convs):
                f = conv(f)
                if j == 0:
                    f = film(f, cond)
                f = F.relu(f)
            skips.append(f)
        c = self.scale(torch.cat([f.mean(dim=(-2, -1)), cond], dim=1))[:, 0]
        for conv, skip in zip(self.dec, reversed(skips[:-1]), strict=True):
            # nearest upsampling by 2 (the padded sizes halve exactly at every level)
            f = f.repeat_interleave(2, dim=-2).repeat_interleave(2, dim=-1)
            f = F.relu(conv(torch.cat([f, skip], dim=1)))
        u = F.pixel_shuffle(self.out(f), 2)[..., :h, :w]
        shape = apply_flips(prior / s_w + u, flip_x, flip_y)
        return shape, torch.log(s_w).view(b) + c

    def forward(self, frames: torch.Tensor, light: torch.Tensor | None = None) -> torch.Tensor:
        """Heights of (B, K, H, W) frames under ``light`` (B, 3), or under the light head's
        estimate pooled over the batch when ``light`` is None."""
        if light is None:
            light = self.estimate_light(frames).pooled().direction()
        return self.heights(frames, light)
