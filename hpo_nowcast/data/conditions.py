"""Named sea conditions: the surrogate's sea, speed and sensors, one small YAML file each.

A condition is what a ship meets: the significant height, peak period and peak enhancement of
a JONSWAP sea, its direction relative to the ship, the ship's speed, how short-crested the sea
is (a cos-2s spreading exponent, ``none`` for long-crested) and what each sensor adds to what
it records. The packaged ones (``hpo_nowcast/conditions/*.yaml``) are given by name
(``hpo-nowcast data generate --condition head-seas``, ``data.condition: head-seas`` in a run
config), any other by the path of its file. The default is the paper's condition, whose runs
are those the package has always generated.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from hpo_nowcast.config import build_typed
from hpo_nowcast.data.seakeeping import (
    GRAVITY,
    VARIABLES,
    SensorNoise,
    SurrogateConfig,
    generate,
    natural_roll_period_s,
    statistics_table,
)
from hpo_nowcast.errors import ConfigError
from hpo_nowcast.paths import packaged_files, packaged_or_file

if TYPE_CHECKING:
    import pandas

DEFAULT_CONDITION = "paper"
KNOT_M_S = 1852.0 / 3600.0


@dataclass(frozen=True)
class Noise:
    """One sensor's noise, in the channel's unit, per sample at the generator's 129.2 Hz."""

    white: float = 0.0
    drift: float = 0.0
    drift_time_s: float = 120.0


@dataclass(frozen=True)
class SeaCondition:
    """One sea condition as its YAML file gives it (every key optional: the paper's)."""

    name: str = DEFAULT_CONDITION
    description: str = ""
    hs_m: float = 7.0
    tp_s: float = 9.2
    gamma: float = 3.3
    heading_deg: float = 300.0  # 0 following, 180 head, 270 beam, 300 from the port quarter
    froude: float | None = None  # give froude or speed_kn (default Fr 0.33)
    speed_kn: float | None = None
    spreading: float | str | None = None  # cos-2s exponent s; none: long-crested
    n_components: int = 200
    noise: dict[str, Noise] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.hs_m <= 0 or self.tp_s <= 0:
            raise ConfigError("hs_m and tp_s: must be positive")
        if not 1.0 <= self.gamma <= 10.0:
            raise ConfigError("gamma: between 1 (Pierson-Moskowitz) and 10")
        if not 0.0 <= self.heading_deg < 360.0:
            raise ConfigError("heading_deg: from 0 (following) up to 360")
        if self.froude is not None and self.speed_kn is not None:
            raise ConfigError("give froude or speed_kn, not both")
        if (self.froude or 1.0) <= 0 or (self.speed_kn or 1.0) <= 0:
            raise ConfigError("froude, speed_kn: must be positive")
        if isinstance(self.spreading, str) and self.spreading.lower() != "none":
            raise ConfigError(
                f"spreading: a cos-2s exponent s > 0, or none, not {self.spreading!r}"
            )
        if isinstance(self.spreading, float) and self.spreading <= 0:
            raise ConfigError("spreading: the cos-2s exponent must be positive")
        if self.n_components < 10:
            raise ConfigError("n_components: at least 10")
        for channel in self.noise:
            if channel not in VARIABLES:
                raise ConfigError(f"noise.{channel}: not a channel ({', '.join(VARIABLES)})")

    @property
    def spreading_s(self) -> float | None:
        """The cos-2s exponent, None where the sea is long-crested."""
        return self.spreading if isinstance(self.spreading, float) else None

    def surrogate(self, seed: int = 5415) -> SurrogateConfig:
        """The surrogate that generates this condition's runs (``seed``: their random draws)."""
        default = SurrogateConfig()
        hull = default.hull
        if self.froude is not None:
            hull = dataclasses.replace(hull, froude=self.froude)
        elif self.speed_kn is not None:
            froude = self.speed_kn * KNOT_M_S / (GRAVITY * hull.lpp_m) ** 0.5
            hull = dataclasses.replace(hull, froude=froude)
        sea = dataclasses.replace(
            default.sea,
            hs_m=self.hs_m,
            tp_s=self.tp_s,
            gamma=self.gamma,
            heading_deg=self.heading_deg,
            n_components=self.n_components,
            spreading_s=self.spreading_s,
        )
        noise = tuple(
            SensorNoise(v, self.noise[v].white, self.noise[v].drift, self.noise[v].drift_time_s)
            for v in VARIABLES
            if v in self.noise
        )
        return SurrogateConfig(sea=sea, hull=hull, seed=seed, noise=noise)

    def summary(self) -> str:
        """One line: the sea, the ship's speed, the crests and the sensors."""
        froude = self.surrogate().hull.froude
        crests = "long-crested" if self.spreading_s is None else f"cos-2s s={self.spreading_s:g}"
        noisy = ", ".join(sorted(self.noise)) or "none"
        return (
            f"{self.name}: Hs {self.hs_m:g} m, Tp {self.tp_s:g} s, gamma {self.gamma:g}, "
            f"heading {self.heading_deg:g} deg, Fr {froude:.3g}, {crests}, "
            f"{self.n_components} components, sensor noise: {noisy}"
        )


def packaged_conditions() -> dict[str, Path]:
    """The shipped conditions by name."""
    return packaged_files("conditions")


def condition_file(condition: str | Path) -> Path:
    """A condition's file: a packaged one by name, else a path."""
    return packaged_or_file(condition, "conditions", "sea condition")


def load_condition(condition: str | Path | None = None) -> SeaCondition:
    """A sea condition by name or file (None: the paper's); bad keys name the file."""
    path = condition_file(DEFAULT_CONDITION if condition is None else condition)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({error})") from None
    raw.setdefault("name", path.stem)
    return build_typed(SeaCondition, raw, source=str(path))


def condition_surrogate(condition: str | Path | None, seed: int = 5415) -> SurrogateConfig:
    """The surrogate of a run config's ``data.condition`` (None: the paper's, exactly the
    default surrogate) at the random draws of ``seed``."""
    if condition is None:
        return SurrogateConfig(seed=seed)
    return load_condition(condition).surrogate(seed)


def describe(seed: int = 5415, condition: str | Path | None = None) -> tuple[str, pandas.DataFrame]:
    """The condition (None: the paper's) and its runs of ``seed`` in two lines, and their
    statistics table."""
    import time

    config = condition_surrogate(condition, seed)
    started = time.perf_counter()
    runs = generate(config)
    seconds = time.perf_counter() - started
    total = sum(len(r) for r in runs) / config.rate_hz
    line = (
        f"{load_condition(condition).summary()}\n"
        f"{len(runs)} runs, {total:.1f} s in all at {config.rate_hz:g} Hz (loaded or generated "
        f"in {seconds:.1f} s); natural roll period {natural_roll_period_s(config.hull):.2f} s"
    )
    return line, statistics_table(runs, config.rate_hz)
