"""The sampling options of one generation, declared once: their fields, checks, help texts and defaults.

The command line's flags and CSV columns, the add-on's job and properties, the batch script and the evaluation
are all built from OPTIONS, so an option is written (and checked) in one place. None means the checkpoint's
recommendation (its JSON's "sampling") for guidance, end_t, retime and smooth, and the sampler's default for
steps. This module imports neither torch nor bpy: the add-on's panel and its worker read it too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import rhythm
from .errors import ConfigError

SAMPLERS = ("ddpm", "ddim", "dpmpp")
DEFAULT_STEPS = {"ddpm": None, "ddim": 50, "dpmpp": 12}  # None = every diffusion step (the paper)
MAX_TEMPERATURE = 10.0  # the style posterior's std times 10 is already far outside anything trained
MAX_SCALE = 100.0  # guidance scales beyond this only amplify the network's error
MAX_SMOOTH = 10.0  # frames: more would blur the strokes themselves


def _number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float, np.number))


def _whole(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer))


def check_sampler(value, what: str = "sampler") -> str:
    """A sampler's name, or ConfigError listing the known ones (prefixed by `what` where it is not plain 'sampler')."""
    if value not in SAMPLERS:
        where = "" if what == "sampler" else f"{what}: "
        raise ConfigError(f"{where}unknown sampler {value!r}; choose one of {', '.join(SAMPLERS)}")
    return str(value)


def check_steps(sampler: str, steps, total_steps: int, what: str = "steps") -> int:
    """The number of sampling steps to use (None: the sampler's default), or ConfigError for a bad count."""
    check_sampler(sampler)
    if steps is None:
        steps = DEFAULT_STEPS[sampler] or total_steps
    if not _whole(steps) or not 1 <= steps <= total_steps:
        raise ConfigError(f"{what} must be an integer from 1 to {total_steps}, got {steps!r}")
    return int(min(steps, total_steps))


def check_scale(value, what: str = "guidance") -> float:
    """A classifier-free guidance scale as a float, or ConfigError naming it: a finite number from 0 to 100."""
    if not _number(value) or not 0 <= value <= MAX_SCALE:
        raise ConfigError(f"{what} must be a number from 0 to {MAX_SCALE:g} (1 = off), got {value!r}")
    return float(value)


def check_blend_weight(value, what: str = "blend weight") -> float:
    """The weight of a blended second style as a float in [0, 1], or ConfigError naming `what`."""
    try:
        w = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must lie in [0, 1], got {value!r}") from None
    if not 0.0 <= w <= 1.0:
        raise ConfigError(f"{what} must lie in [0, 1], got {w:g}")
    return w


def check_end_t(end_t, steps: int, what: str = "end_t") -> int:
    """end_t as an int in [0, steps), or ConfigError naming it."""
    if not _whole(end_t) or not 0 <= end_t < steps:
        raise ConfigError(f"{what} must be a whole timestep in [0, {steps - 1}], got {end_t!r}")
    return int(end_t)


def check_smooth(value, what: str = "smooth") -> float:
    """The output smoothing sd as a float in [0, MAX_SMOOTH] frames, or ConfigError naming it."""
    if not _number(value) or not 0 <= value <= MAX_SMOOTH:
        raise ConfigError(f"{what} must be a number of frames in [0, {MAX_SMOOTH:g}], got {value!r}")
    return float(value)


def check_temperature(value, what: str = "temperature") -> float:
    """The style posterior temperature as a float, or ConfigError naming it: a finite number from 0 to 10."""
    if not _number(value) or not 0 <= value <= MAX_TEMPERATURE:
        raise ConfigError(f"{what} must be a number from 0 (the example's mean) to {MAX_TEMPERATURE:g}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Option:
    """One field of SamplingOptions as every front end shows it: a flag/column, a help text, a type and limits."""

    name: str  # the field, the CSV column and (with dashes) the flag
    type: type  # str, int or float: how a flag or a cell is read
    help: str
    default: object = None  # None: the checkpoint's recommendation (or the sampler's, for steps)
    unset: object = None  # what a checkpoint that names none recommends (None: not a recommendation)
    label: str = ""  # the add-on's field name
    low: float | None = None
    high: float | None = None  # None: no fixed upper bound (it depends on the model)
    soft_high: float | None = None  # the add-on's slider end
    metavar: str | None = None

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


OPTIONS = (
    Option("sampler", str, "diffusion sampler: ddpm (every step, as the paper) | ddim | dpmpp (fast, default)",
           default="dpmpp", label="Sampler", metavar="NAME"),
    Option("steps", int, "sampling steps (default: 12 dpmpp, 50 ddim, all for ddpm)", label="Steps", low=1, metavar="K"),
    Option("guidance", float, "classifier-free guidance scale on style (1 = off; default: the model's, see gesture info)",
           unset=1.0, label="Guidance", low=0.0, high=MAX_SCALE, soft_high=5.0, metavar="G"),
    Option("end_t", int, "diffusion timestep the sampling chain stops at, keeping its clean estimate (0 = all the way; "
           "default: the model's, see gesture info)", unset=0, label="Stop At t", low=0, metavar="T"),
    Option("retime", float, "seconds the generated stroke ends may be moved onto the speech's onsets by a bounded "
           f"time warp that keeps the poses (0 = off, at most {rhythm.MAX_RETIME_S:g}; default: the model's)",
           unset=0.0, label="Retime To Beats (s)", low=0.0, high=rhythm.MAX_RETIME_S, metavar="SECONDS"),
    Option("smooth", float, "sd in frames of the Gaussian the sampled motion is smoothed with over time; 0 = off; "
           "default: the model's", unset=0.0, label="Smooth (frames)", low=0.0, high=MAX_SMOOTH, metavar="FRAMES"),
    Option("temperature", float, "style posterior temperature: how far a take may vary around the example's style "
           "(0 = the example's mean embedding; default 1)", default=1.0, label="Temperature", low=0.0,
           high=MAX_TEMPERATURE, soft_high=2.0, metavar="T"),
)
OPTION = {o.name: o for o in OPTIONS}


@dataclass(frozen=True)
class ModelSampling:
    """What SamplingOptions.validate needs of a model, without its weights (e.g. read from a checkpoint's JSON)."""

    diffusion_steps: int = 1000
    sampling: dict = dataclasses.field(default_factory=dict)  # the checkpoint's recommendations
    path: str | None = None


@dataclass(frozen=True)
class SamplingOptions:
    """How a take is sampled (see the module docstring). The seed is not one of them: the add-on draws several
    takes, one seed each, with the same options."""

    sampler: str = "dpmpp"
    steps: int | None = None
    guidance: float | None = None
    end_t: int | None = None
    retime: float | None = None
    smooth: float | None = None
    temperature: float = 1.0

    def validate(self, model, flags: bool = False) -> SamplingOptions:
        """The options with every None resolved for `model` (a LoadedModel or ModelSampling) and every field
        checked, or ConfigError naming the first bad one (by its flag, --end-t, with flags)."""
        def what(name):
            return OPTION[name].flag if flags else name

        n = int(model.diffusion_steps)
        rec = dict(getattr(model, "sampling", None) or {})

        def given(name):
            v = getattr(self, name)
            return rec.get(name, OPTION[name].unset) if v is None else v

        sampler = check_sampler(self.sampler, what("sampler"))
        steps = check_steps(sampler, self.steps, n, what("steps"))
        guidance = check_scale(given("guidance"), what("guidance"))
        try:
            end_t = check_end_t(given("end_t"), n, what("end_t"))
        except ConfigError as e:
            path = getattr(model, "path", None)
            raise ConfigError(f"{e} ({Path(path).name} has {n} diffusion steps)" if path else str(e)) from None
        retime = rhythm.check_retime(given("retime"), what("retime"))
        smooth = check_smooth(given("smooth"), what("smooth"))
        temperature = check_temperature(self.temperature, what("temperature"))
        return SamplingOptions(sampler, steps, guidance, end_t, retime, smooth, temperature)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SamplingOptions:
        """The options a to_dict wrote (e.g. the add-on worker's JSON); unknown keys are an error, not ignored."""
        unknown = sorted(set(d) - set(OPTION))
        if unknown:
            raise ConfigError(f"unknown sampling option(s) {', '.join(unknown)}; known: {', '.join(OPTION)}")
        return cls(**d)

