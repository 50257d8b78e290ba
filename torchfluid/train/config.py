"""The training config of ``torchfluid train``: its own tree of frozen dataclasses, loaded by the
experiment config's machinery (:func:`load_train_config`: YAML with ``extends:``, ``--set``,
every value checked).

>>> cfg = load_train_config(None, ["optim.steps=10"])
>>> cfg.optim.steps, cfg.model.arch
(10, 'sfs_unet')
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchfluid.config import load_config, param, section
from torchfluid.scenes.families import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    SLOPE_RMS,
    TRAIN_FAMILIES,
    WAVELENGTH_PX,
)

#: The analytic scenes validated on (and measured by ``bench sfs``).
ANALYTIC_SCENES = ("gentle_waves", "slight_waves", "fountain", "surge")


@dataclass(frozen=True)
class ModelConfig:
    """The network (:class:`~torchfluid.heightfield.sfs_net.SFSUNet`)."""

    arch: str = param("sfs_unet", "Registered architecture (heightfield.learned.ARCHITECTURES).",
                      choices=("sfs_unet",))
    widths: tuple[int, ...] = param(
        (12, 24, 48), "Channels per U-Net level (level 0 at half resolution).", ge=1,
        nonempty=True,
    )
    frames: int = param(1, "Consecutive frames seen at once (odd; 1 = single-frame).", ge=1,
                        odd=True)
    prior_eps: float = param(1e-3, "Noise level of the Wiener inverse the U-Net corrects.", gt=0.0)
    prior_pad: float = param(0.5, "Zero padding of the Wiener FFT, fraction of the size.", ge=0.0)
    light_width: int = param(16, "First-layer channels of the light head (0: none).", ge=0)
    noise_input: bool = param(
        False, "Condition the correction on the frame's noise level relative to its contrast."
    )


@dataclass(frozen=True)
class DataConfig:
    """Training data, made on the fly: random wave families rendered by the Lambertian camera
    under randomized lights and cameras (:mod:`torchfluid.train.data`)."""

    families: tuple[str, ...] = param(TRAIN_FAMILIES, "Wave families trained on.",
                                      choices=FAMILIES, nonempty=True)
    batch_size: int = param(16, "Samples per step and process.", ge=1)
    views: int = param(2, "Renders of each drawn surface (other light and camera) per batch.",
                       ge=1)
    sizes: tuple[int, ...] = param(
        (48, 64, 96), "Image sides drawn per step (height and width separately), pixels.", ge=16,
        le=4096, nonempty=True,
    )
    wavelength_px: tuple[float, ...] = param(
        WAVELENGTH_PX, "[min, max] peak wavelength, pixels (log-uniform).", length=2, gt=0.0,
        ordered=True,
    )
    slope_rms: tuple[float, ...] = param(
        SLOPE_RMS, "[min, max] rms slope of the linear surface (log-uniform).", length=2, gt=0.0,
        ordered=True,
    )
    slant_deg: tuple[float, ...] = param(
        (5.0, 60.0), "[min, max] light slant, degrees (uniform), besides the near-overhead share.",
        length=2, ge=0.0, lt=90.0, ordered=True,
    )
    overhead_share: float = param(
        0.15, "Share of lights near overhead (slant uniform in overhead_deg).", ge=0.0, le=1.0
    )
    overhead_deg: tuple[float, ...] = param(
        (0.3, 5.0), "[min, max] slant of the near-overhead lights, degrees.", length=2, ge=0.0,
        lt=90.0, ordered=True,
    )
    albedo: tuple[float, ...] = param((0.3, 1.0), "[min, max] albedo.", length=2, ge=0.0,
                                      ordered=True)
    ambient: tuple[float, ...] = param(
        (0.0, 0.3), "[min, max] ambient, as a fraction of the albedo.", length=2, ge=0.0,
        ordered=True,
    )
    exposure: tuple[float, ...] = param(
        (0.6, 1.4), "[min, max] exposure gain on albedo and ambient.", length=2, gt=0.0,
        ordered=True,
    )
    gamma_share: float = param(0.3, "Share of frames with a display gamma.", ge=0.0, le=1.0)
    gamma: tuple[float, ...] = param((1.0, 2.4), "[min, max] display gamma.", length=2, gt=0.0,
                                     ordered=True)
    specular_share: float = param(0.3, "Share of frames with specular highlights.", ge=0.0,
                                  le=1.0)
    specular: tuple[float, ...] = param((0.05, 0.6), "[min, max] Blinn-Phong weight.", length=2,
                                        ge=0.0, ordered=True)
    shininess: tuple[float, ...] = param(
        (10.0, 200.0), "[min, max] Blinn-Phong exponent (log-uniform).", length=2, gt=0.0,
        ordered=True,
    )
    noise_share: float = param(0.5, "Share of frames with sensor noise.", ge=0.0, le=1.0)
    noise_std: tuple[float, ...] = param(
        (0.002, 0.03), "[min, max] sensor noise std (log-uniform).", length=2, gt=0.0,
        ordered=True,
    )
    quantize_share: float = param(0.85, "Share of frames rounded to 8 bits.", ge=0.0, le=1.0)
    blur_share: float = param(0.4, "Share of frames blurred (optics).", ge=0.0, le=1.0)
    blur_px: tuple[float, ...] = param(
        (0.3, 1.2), "[min, max] Gaussian blur sigma, pixels.", length=2, gt=0.0, ordered=True
    )
    pixel_size: tuple[float, ...] = param(
        (0.002, 0.02), "[min, max] pixel size, metres (log-uniform; sets the waves' speed).",
        length=2, gt=0.0, ordered=True,
    )
    fps: tuple[float, ...] = param((15.0, 60.0), "[min, max] frame rate (multi-frame input).",
                                   length=2, gt=0.0, ordered=True)


@dataclass(frozen=True)
class OptimConfig:
    """Optimizer, schedule and loss."""

    steps: int = param(4000, "Optimizer steps.", ge=1)
    lr: float = param(2e-3, "Peak learning rate (AdamW).", gt=0.0)
    weight_decay: float = param(1e-4, "AdamW weight decay.", ge=0.0)
    warmup: int = param(100, "Linear warm-up steps; then a cosine decay to min_lr.", ge=0)
    min_lr: float = param(0.05, "Final learning rate, as a fraction of lr.", ge=0.0, le=1.0)
    grad_clip: float = param(1.0, "Gradient norm clip (0: none).", ge=0.0)
    scale_weight: float = param(0.1, "Weight of the log-scale loss beside the shape loss.",
                                ge=0.0)
    light_weight: float = param(0.3, "Weight of the light head's loss.", ge=0.0)
    estimated_light_share: float = param(
        0.5,
        "Share of steps whose heights are computed under the light head's estimate (axis and "
        "slant; the sign the true one's) instead of the true light.",
        ge=0.0, le=1.0,
    )
    estimated_light_from: float = param(
        0.3, "Fraction of the steps after which the estimated light is used (the light head has "
        "learned something by then).", ge=0.0, le=1.0,
    )


@dataclass(frozen=True)
class ValidationConfig:
    """Validation: families held out of training and the analytic scenes, fixed draws."""

    every: int = param(250, "Validate every k steps (and at the end; 0: only at the end).", ge=0)
    families: tuple[str, ...] = param(HELD_OUT_FAMILIES, "Held-out families validated on.",
                                      choices=FAMILIES)
    samples: int = param(6, "Draws per family.", ge=1)
    size: int = param(96, "Image side of the family draws, pixels.", ge=16, le=4096)
    scenes: tuple[str, ...] = param(ANALYTIC_SCENES, "Analytic scenes validated on.",
                                    choices=ANALYTIC_SCENES)
    scene_frames: int = param(3, "Frames per analytic scene.", ge=1)
    scene_resolution: int = param(128, "Resolution of the analytic scenes.", ge=16, le=4096)
    slant_deg: float = param(45.0, "Slant of the validation light, degrees (the bench's oblique).",
                             ge=0.0, lt=90.0)
    tilts_deg: tuple[float, ...] = param(
        (45.0, 160.0, 290.0), "Tilts of the validation light, degrees (cycled over the draws)."
    )
    seed: int = param(12345, "Seed of the validation draws.", ge=0, le=2**32 - 1)


@dataclass(frozen=True)
class TrainOutputConfig:
    """What the run directory gets and how often."""

    log_every: int = param(10, "Log the training losses every k steps.", ge=1)
    checkpoint_every: int = param(250, "Write a checkpoint every k steps (0: only at the end).",
                                  ge=0)
    keep_checkpoints: int = param(2, "Newest checkpoints kept.", ge=1)
    images: int = param(2, "Image strips per validation family and scene.", ge=0)


@dataclass(frozen=True)
class TrainConfig:
    """A training run of the learned height-field stage."""

    name: str = param("train", "Run name; the run dir is runs/<name>/<timestamp>/.")
    seed: int = param(0, "Seed of the weights' initialization and of the data (per rank).",
                      ge=0, le=2**63 - 1)
    device: str = param("auto", "auto | cpu | cuda.", choices=("auto", "cpu", "cuda"))
    threads: int = param(0, "torch threads per process (0: torch's default).", ge=0, le=1024)
    model: ModelConfig = section(ModelConfig, "The network.")
    data: DataConfig = section(DataConfig, "Training data.")
    optim: OptimConfig = section(OptimConfig, "Optimizer, schedule, loss.")
    validation: ValidationConfig = section(ValidationConfig, "Held-out validation.")
    output: TrainOutputConfig = section(TrainOutputConfig, "Run outputs.")


def load_train_config(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()
                      ) -> TrainConfig:
    """A :class:`TrainConfig` from YAML (with ``extends:``) and ``key=value`` overrides.

    Raises:
        ConfigError: unreadable file, unknown key, wrong type, value out of range, a training
            family that is also validated on.
    """
    from torchfluid.errors import ConfigError

    cfg = load_config(path, overrides, root=TrainConfig)
    both = sorted(set(cfg.data.families) & set(cfg.validation.families))
    if both:
        raise ConfigError(
            f"validation.families must be held out of data.families; both hold {', '.join(both)}"
        )
    return cfg


def arch_kwargs(model: ModelConfig) -> dict[str, Any]:
    """The constructor arguments of the network of ``model`` (plain types)."""
    return {
        "widths": list(model.widths), "frames": model.frames, "prior_eps": model.prior_eps,
        "prior_pad": model.prior_pad, "light_width": model.light_width,
        "noise_input": model.noise_input,
    }
