"""The learned height-field stage: a network from a checkpoint, run like any height-field stage.

A checkpoint is a plain dict, loadable with ``torch.load(weights_only=True)``::

    {"format": "torchfluid.learned/1",
     "arch": "<name registered with register_arch>",
     "arch_kwargs": {...plain types...},
     "state_dict": {...tensors...},
     "trained_on": {...plain types: the training config, steps, data, validation...}}

``trained_on`` is optional (a checkpoint written by hand may lack it). The network maps frames
(T, 1, H, W) in [0, 1] to heights (T, 1, H, W) in pixel units (the stage scales them to metres and
removes the per-frame mean, as for every stage). A network whose class sets ``takes_light``
(:class:`~torchfluid.heightfield.sfs_net.SFSUNet`, architecture ``sfs_unet``) also takes the light
and estimates it: :class:`LearnedStage` gives it the configured light (``heightfield.light_input:
given``) or its own estimate (``estimate``, its side chosen by the skewness of the heights:
:func:`crest_side`), kept in :attr:`LearnedStage.light_estimate`.

``heightfield.checkpoint`` picks the file; left empty it is :data:`DEFAULT_CHECKPOINT`, the
network shipped inside the package (trained by ``configs/train/sfs_unet.yaml``, see
docs/BENCHMARKS.md, "The learned height-field stage"). :class:`TinyHeightNet` (``tiny_conv``) is a
minimal reference architecture.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchfluid.config import Config
from torchfluid.errors import UserError
from torchfluid.heightfield import sfs_net
from torchfluid.heightfield.light_estimate import LightEstimate, frame_skewness
from torchfluid.heightfield.pentland import configured_regularization, with_agreed_mean_slope
from torchfluid.heightfield.quality import OVERBRIGHT_WARN_FRACTION
from torchfluid.heightfield.sfs_net import SFSUNet
from torchfluid.heightfield.stage import HeightFieldStage, register_stage
from torchfluid.imaging import ImageModel, Light, input_pixel_size
from torchfluid.runtime import write_torch

CHECKPOINT_FORMAT = "torchfluid.learned/1"
#: The checkpoint shipped inside the package: the default of ``heightfield.checkpoint``.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "sfs_unet.pt"
#: Where a light-taking network's light comes from (``heightfield.light_input``).
LIGHT_INPUTS = ("given", "estimate")

#: Registered architectures: name -> nn.Module class (built as ``cls(**arch_kwargs)``).
ARCHITECTURES: dict[str, Callable[..., nn.Module]] = {}


def register_arch(name: str) -> Callable[[type[nn.Module]], type[nn.Module]]:
    """Register an ``nn.Module`` class as architecture ``name`` of learned checkpoints."""

    def register(cls: type[nn.Module]) -> type[nn.Module]:
        ARCHITECTURES[name] = cls
        return cls

    return register


register_arch("sfs_unet")(SFSUNet)


@register_arch("tiny_conv")
class TinyHeightNet(nn.Module):
    """A small fully convolutional net: frames -> heights in pixel units.

    ``layers`` 3x3 convolutions (reflect padding) with ReLU between, on the frame minus its mean
    brightness; receptive field ``2 * layers + 1`` pixels.

    Args:
        channels: hidden channels.
        layers: number of convolutions (>= 2).

    >>> TinyHeightNet(8, 3)(torch.rand(2, 1, 16, 16)).shape
    torch.Size([2, 1, 16, 16])
    """

    def __init__(self, channels: int = 16, layers: int = 4) -> None:
        super().__init__()
        if layers < 2 or channels < 1:
            raise ValueError(f"need layers >= 2 and channels >= 1, got {layers}, {channels}")
        mods: list[nn.Module] = []
        c_in = 1
        for i in range(layers):
            c_out = 1 if i == layers - 1 else channels
            mods.append(nn.Conv2d(c_in, c_out, 3, padding=1, padding_mode="reflect"))
            if i < layers - 1:
                mods.append(nn.ReLU())
            c_in = c_out
        self.net = nn.Sequential(*mods)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.net(frames - frames.mean(dim=(-2, -1), keepdim=True))


def _check_plain(value: Any, where: str) -> None:
    if value is None or isinstance(value, (bool, int, float, str)):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where}: keys must be strings, got {k!r}")
            _check_plain(v, f"{where}.{k}")
        return
    raise ValueError(f"{where} must hold plain types only, got {type(value).__name__}")


def save_learned_checkpoint(
    path: str | Path, model: nn.Module, arch: str, arch_kwargs: dict[str, Any] | None = None,
    trained_on: dict[str, Any] | None = None,
) -> Path:
    """Save ``model`` as a learned-stage checkpoint (atomically).

    Args:
        path: output file.
        model: an instance of the registered architecture ``arch``.
        arch: registered architecture name.
        arch_kwargs: the constructor arguments of ``model`` (plain types).
        trained_on: what the network was trained on (plain types), or None.

    >>> net = TinyHeightNet(channels=8)
    >>> save_learned_checkpoint("net.pt", net, "tiny_conv", {"channels": 8})  # doctest: +SKIP
    """
    if not isinstance(arch, str) or arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; registered: {', '.join(ARCHITECTURES)}")
    kwargs = dict(arch_kwargs or {})
    _check_plain(kwargs, "arch_kwargs")
    if trained_on is not None:
        _check_plain(trained_on, "trained_on")
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    ckpt = {"format": CHECKPOINT_FORMAT, "arch": arch, "arch_kwargs": kwargs, "state_dict": state}
    if trained_on is not None:
        ckpt["trained_on"] = trained_on
    write_torch(path, ckpt)
    return Path(path)


@dataclass(frozen=True)
class LearnedCheckpoint:
    """A loaded learned-stage checkpoint.

    Attributes:
        path: the file.
        arch: the architecture name.
        arch_kwargs: its constructor arguments.
        network: the network, in eval mode.
        trained_on: what it was trained on (empty when the file does not say).
    """

    path: Path
    arch: str
    arch_kwargs: dict[str, Any]
    network: nn.Module
    trained_on: dict[str, Any] = field(default_factory=dict)


def read_learned_checkpoint(
    path: str | Path, device: torch.device | str = "cpu"
) -> LearnedCheckpoint:
    """A learned-stage checkpoint, its network on ``device`` in eval mode.

    Raises:
        UserError: a missing file, not a checkpoint (corrupt, or another format), an unknown
            architecture, weights that do not fit it.
    """
    p = Path(path)
    if not p.is_file():
        raise UserError(f"learned-stage checkpoint not found: {p}")
    try:
        ckpt = torch.load(p, map_location=device, weights_only=True)
    except OSError:
        raise  # a file that cannot be read (permissions): its own one line
    except Exception as exc:  # noqa: BLE001 (any unpickling failure is a bad file)
        raise UserError(
            f"{p} is not a loadable checkpoint: expected a torch.save file of a "
            f"{CHECKPOINT_FORMAT} dict (torchfluid train writes one, learned.pt)"
        ) from exc
    need = ("arch", "arch_kwargs", "state_dict")
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in need):
        raise UserError(
            f"{p} is not a learned-stage checkpoint: expected a dict with keys {', '.join(need)}"
        )
    found = ckpt.get("format")
    if found != CHECKPOINT_FORMAT:
        raise UserError(
            f"{p} has checkpoint format {found!r}, not {CHECKPOINT_FORMAT!r} (a run checkpoint of "
            "torchfluid reconstruct or train is not a learned-stage checkpoint: export one with "
            "torchfluid train, which writes learned.pt)"
        )
    arch = ckpt["arch"]
    if not isinstance(arch, str) or arch not in ARCHITECTURES:
        raise UserError(
            f"{p}: unknown architecture {arch!r}; registered: {', '.join(sorted(ARCHITECTURES))}"
        )
    if not isinstance(ckpt["arch_kwargs"], dict):
        raise UserError(
            f"{p}: arch_kwargs must be a dict, got {type(ckpt['arch_kwargs']).__name__}"
        )
    if not isinstance(ckpt["state_dict"], dict):
        raise UserError(f"{p}: state_dict must be a dict, got {type(ckpt['state_dict']).__name__}")
    try:
        model = ARCHITECTURES[arch](**ckpt["arch_kwargs"])
        model.load_state_dict(ckpt["state_dict"])
    except (TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0]
        raise UserError(f"{p}: weights do not fit architecture {arch!r}: {first}") from exc
    broken = [name for name, t in model.state_dict().items()
              if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if broken:
        raise UserError(
            f"{p}: {len(broken)} weight tensor(s) hold NaN or inf (first: {broken[0]}): the "
            "training that wrote it diverged; train again with a lower optim.lr"
        )
    trained_on = ckpt.get("trained_on") or {}
    if not isinstance(trained_on, dict):
        trained_on = {}
    return LearnedCheckpoint(p, arch, dict(ckpt["arch_kwargs"]), model.to(device).eval(),
                             trained_on)


def load_learned_checkpoint(path: str | Path, device: torch.device | str = "cpu") -> nn.Module:
    """The network saved in a learned-stage checkpoint, on ``device``, in eval mode.

    Raises:
        UserError: missing file, not a checkpoint, unknown architecture, mismatched weights.
    """
    return read_learned_checkpoint(path, device).network


def light_angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angles in degrees between (..., 3) light directions.

    >>> light_angle_deg(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 1.0]))
    tensor(90.)
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    return torch.rad2deg(torch.acos((a * b).sum(dim=-1).clamp(-1.0, 1.0)))


def temporal_windows(frames: torch.Tensor, k: int) -> torch.Tensor:
    """(T, 1, H, W) frames -> (T, K, H, W): each frame with its ``K // 2`` neighbours on either
    side, the first and last frames repeated at the ends.

    >>> temporal_windows(torch.arange(3.0).view(3, 1, 1, 1), 3)[:, :, 0, 0].tolist()
    [[0.0, 0.0, 1.0], [0.0, 1.0, 2.0], [1.0, 2.0, 2.0]]
    """
    if k == 1:
        return frames
    t = frames.shape[0]
    half = k // 2
    index = (torch.arange(t)[:, None] + torch.arange(-half, half + 1)[None, :]).clamp(0, t - 1)
    return frames[:, 0][index.to(frames.device)]


def crest_side(
    network: nn.Module, windows: torch.Tensor, direction: torch.Tensor, pooled: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The side of an estimated light: ``direction`` (B, 3) or its mirror (tilt + 180 deg),
    whichever the network's heights of ``windows`` (B, K, H, W) are the more positively skewed
    under; and those heights (B, 1, H, W).

    The image of ``z`` under a light is that of ``-z`` under its mirror, so only the waves' shape
    tells the two apart: crests are sharper than troughs (positive skewness). A light head's own
    sign learns that cue poorly from a pooled feature; the skewness of the heights reads it
    directly. ``pooled``: one side for all B (the frames of one video), from the summed evidence;
    else one per sample. An exact tie keeps ``direction``.
    """
    mirror = direction * direction.new_tensor([-1.0, -1.0, 1.0])
    z = network.heights(windows, direction)
    z_mirror = network.heights(windows, mirror)
    evidence = frame_skewness(z_mirror) - frame_skewness(z)
    if pooled:
        evidence = evidence.sum().expand_as(evidence)
    flip = evidence > 0
    return (torch.where(flip[:, None], mirror, direction),
            torch.where(flip[:, None, None, None], z_mirror, z))


class LearnedStage(HeightFieldStage):
    """A network (frames -> heights in pixel units) as a height-field stage.

    For a network that takes the light (``takes_light``), the light is ``light`` when
    ``light_input`` is ``given``, or the network's own estimate when it is ``estimate``: its
    light head's, pooled over the frames of each call (a video's light does not change), with
    the side chosen by :func:`crest_side`. The estimate of the last call is kept in
    :attr:`light_estimate`, (T, 3) unit vectors towards the light (None with ``given``: the light
    is not estimated).

    A network that reads each frame relative to its mean brightness (its class sets
    ``relative_brightness``, as ``sfs_unet``) cannot see the frame's mean slope (a tilted plane, as
    in a sloshing tank). In a walled tank (``mean_slope``; a periodic patch of open water has no
    mean slope) with the camera known (``model`` with an absolute reflectance), that plane is read
    from the mean reflectance as ``pentland`` reads it
    (:func:`~torchfluid.heightfield.pentland.with_mean_slope`) and added to its heights, under the
    light in use: the given one, or the network's own estimate (the plane lies along the light's
    tilt, so a mirrored estimate inverts it with the waves). The waves' own darkening
    enters that reading, and the network's slope energy is often off, so a frame gets the plane
    only where ``pentland``'s linear heights read the same plane
    (:func:`~torchfluid.heightfield.pentland.with_agreed_mean_slope`), and not where it has
    over-bright pixels (specular highlights: the clipped reflectance's mean reads as a tilt).

    Args:
        network: the module.
        pixel_size: pixel size in metres.
        height_scale: multiplier from pixel units to ``pixel_size`` metres.
        light: the light (needed by a light-taking network with ``light_input = given``).
        light_input: ``given`` or ``estimate``.
        trained_on: what the network was trained on (reported, not used).
        model: the camera, for the mean slope; None, or one whose reflectance is not absolute:
            no plane is added.
        regularization: ``pentland``'s Tikhonov weight, for the linear heights the plane is
            checked against (None: the frame size's).
        mean_slope: whether the surface can have a mean slope (walls; ``sph.periodic: false``).
        frame_by_frame: run the network on one frame (its temporal window) at a time, the light
            given: a convolution's rounding depends on the batch it runs in, so only then is a
            frame's heights the same bit for bit whatever chunk it comes in. The render fit
            started from them needs that (it would turn the rounding into a 1 % difference);
            batches are faster (docs/BENCHMARKS.md, 'lambert_fit').

    Raises:
        ValueError: an unknown ``light_input``, or ``given`` without a light.
    """

    def __init__(
        self, network: nn.Module, pixel_size: float, height_scale: float = 1.0,
        light: Light | None = None, light_input: str = "given",
        trained_on: dict[str, Any] | None = None, model: ImageModel | None = None,
        regularization: float | None = None, mean_slope: bool = True,
        frame_by_frame: bool = False,
    ) -> None:
        super().__init__(pixel_size, height_scale)
        if light_input not in LIGHT_INPUTS:
            raise ValueError(f"light_input must be one of {LIGHT_INPUTS}, got {light_input!r}")
        self.takes_light = bool(getattr(network, "takes_light", False))
        if self.takes_light and light_input == "given" and light is None:
            raise ValueError("a light-taking network with light_input 'given' needs the light")
        self.network = network
        self.light = light
        self.light_input = light_input
        self.trained_on = dict(trained_on or {})
        self.model = model
        self.regularization = None if regularization is None else float(regularization)
        #: whether :meth:`estimate` adds the plane of the mean reflectance (see above)
        self.adds_plane = (
            bool(getattr(network, "relative_brightness", False))
            and model is not None and model.absolute and mean_slope
        )
        #: (T, 3) the network's light estimate for the frames of the last call, or None.
        self.light_estimate: torch.Tensor | None = None
        #: see the class doc (Args)
        self.frame_by_frame = bool(frame_by_frame)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, pixel_size: float, height_scale: float = 1.0,
        light: Light | None = None, light_input: str = "given", model: ImageModel | None = None,
        regularization: float | None = None, mean_slope: bool = True,
    ) -> LearnedStage:
        ckpt = read_learned_checkpoint(path)
        return cls(ckpt.network, pixel_size, height_scale, light, light_input, ckpt.trained_on,
                   model, regularization, mean_slope)

    @torch.no_grad()  # an inference stage: its heights carry no graph
    def estimate(self, frames: torch.Tensor) -> torch.Tensor:
        windows = (temporal_windows(frames, int(getattr(self.network, "frames", 1)))
                   if self.takes_light else frames)
        if self.takes_light and self.light_input == "estimate":
            if getattr(self.network, "light_head", None) is None:
                raise UserError("heightfield.light_input = 'estimate' needs a network with a "
                                "light head; this checkpoint has none")
            self.light_estimate, z = self.estimated_light(windows)  # one light for the chunk
            return self._with_plane(self._checked(z, frames), frames)
        direction = (torch.tensor(self.light.direction(), dtype=frames.dtype,
                                  device=frames.device)[None] if self.takes_light else None)
        batches = ([slice(k, k + 1) for k in range(frames.shape[0])] if self.frame_by_frame
                   else [slice(None)])
        out = []
        for batch in batches:
            part = windows[batch]
            z = (self.network(part) if direction is None
                 else self.network.heights(part, direction.expand(part.shape[0], 3)))
            out.append(self._checked(z, frames[batch]))
        return self._with_plane(out[0] if len(out) == 1 else torch.cat(out), frames)

    @staticmethod
    def _checked(z: Any, frames: torch.Tensor) -> torch.Tensor:
        if not isinstance(z, torch.Tensor) or z.shape != frames.shape:
            shape = tuple(z.shape) if isinstance(z, torch.Tensor) else type(z).__name__
            raise UserError(
                f"the learned network returned {shape} for frames {tuple(frames.shape)}: its "
                "architecture must map (T, 1, H, W) frames to (T, 1, H, W) heights"
            )
        return z

    def _with_plane(self, z: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """``z`` with the mean slope the frames' reflectance reads (see the class doc), where the
        stage adds one."""
        if not (self.adds_plane and self.model is not None):
            return z
        light = (Light.from_direction(self.light_estimate[0].tolist())
                 if self.light_input == "estimate" and self.light_estimate is not None
                 else self.light)
        if light is None:
            return z
        return with_agreed_mean_slope(
            z, self.model.reflectance(frames), light, self.regularization,
            self.model.overbright_fraction(frames) <= OVERBRIGHT_WARN_FRACTION,
        )

    def overbright_fraction(self, frames: torch.Tensor) -> torch.Tensor:
        """(T,) share of each frame's pixels brighter than the camera allows (its
        :class:`~torchfluid.imaging.ImageModel`'s, when it has one), else those the sensor
        clipped."""
        if self.model is None:
            return super().overbright_fraction(frames)
        return self.model.overbright_fraction(frames)

    def estimated_light(
        self, windows: torch.Tensor, each: sfs_net.LightEstimate | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The network's light for (T, K, H, W) ``windows``, (T, 3): its light head's, pooled over
        them, on the side :func:`crest_side` chooses from all of them (on a few frames the
        skewness is a noisy cue); and the network's heights under it (T, 1, H, W). ``each``:
        the light head's estimate for the windows, when the caller has it."""
        each = self.network.estimate_light(windows) if each is None else each
        return crest_side(self.network, windows, each.pooled().direction())

    def light_estimate_deg(self) -> list[tuple[float, float]] | None:
        """(tilt, slant) in degrees of :attr:`light_estimate` per frame, or None."""
        if self.light_estimate is None:
            return None
        out = []
        for v in self.light_estimate.detach().cpu().double().tolist():
            light = Light.from_direction(v)
            out.append((light.tilt_deg, light.slant_deg))
        return out

    def extra_repr(self) -> str:
        return f"light_input={self.light_input}, " + super().extra_repr()


def estimate_light_learned(frames: torch.Tensor, stage: LearnedStage, tilt: float | None,
                           slant: float | None) -> LightEstimate:
    """The light of ``frames`` (T, 1, H, W) by ``stage``'s own estimate (``light.estimator:
    learned``): the given angles as they are, the others the network's (its light head pooled
    over the frames, the side by :func:`crest_side`). The uncertainties are the spread of the
    head's per-frame axes and slants over ``sqrt(T)``; the head's own error is not in them.

    Raises:
        UserError: the stage's network has no light head.
    """
    if getattr(stage.network, "light_head", None) is None:
        raise UserError("light.estimator = 'learned' needs a network with a light head; this "
                        "checkpoint (heightfield.checkpoint) has none")
    with torch.no_grad():
        windows = temporal_windows(frames, int(getattr(stage.network, "frames", 1)))
        each = stage.network.estimate_light(windows)
        direction, _ = stage.estimated_light(windows, each)
    found = Light.from_direction(direction[0].tolist())
    axes = torch.rad2deg(0.5 * torch.atan2(each.axis[:, 1], each.axis[:, 0])).double()
    off_axis = torch.remainder(axes - found.tilt_deg + 90.0, 180.0) - 90.0

    def spread(values: torch.Tensor) -> float:
        return float(values.std()) / math.sqrt(values.numel()) if values.numel() > 1 else 0.0

    light = Light(found.tilt_deg if tilt is None else float(tilt),
                  min(found.slant_deg, 89.0) if slant is None else float(slant))
    return LightEstimate(
        light, tilt is None, slant is None,
        spread(off_axis) if tilt is None else 0.0,
        spread(torch.rad2deg(each.slant.double())) if slant is None else 0.0,
        "the learned stage's estimate (its side by the heights' skewness: crests are sharper "
        "than troughs)" if tilt is None else "given",
        estimator="learned",
    )


def checkpoint_path(cfg: Config) -> Path:
    """The learned-stage checkpoint of ``cfg``: ``heightfield.checkpoint``, or the shipped one."""
    given = cfg.heightfield.checkpoint
    return DEFAULT_CHECKPOINT if given in (None, "") else Path(given)


@register_stage("learned", classical=False)
def _build_learned(cfg: Config) -> LearnedStage:
    h = cfg.heightfield
    return LearnedStage.from_checkpoint(
        checkpoint_path(cfg), input_pixel_size(cfg), h.height_scale,
        Light.from_config(cfg.light), h.light_input, ImageModel.from_config(cfg),
        configured_regularization(cfg), mean_slope=not cfg.sph.periodic,
    )

