"""From the command line to validated points: ``--grid``, ``--seeds``, the cartesian product.

``--grid dotted.key=v1,v2,...`` sweeps one config field over its values (each read as YAML,
as ``--set`` reads its value; commas inside brackets or quotes do not split, so
``--grid scenario.station.surface.point=[0.3,0,0.41],[0.3,0,0.40]`` has two values).
``--seeds 0:20`` is seeds 0..19 (Python's ``range``), ``--seeds 3`` one seed, ``--seeds 1,5,9``
a list. Every point's full :class:`~mfi_drake.run.config.RunConfig` is built here, in the client,
through :func:`mfi_drake.run.config.load_run_config` (the one path ``simulate`` takes) and
validated, so a bad value is refused by its dotted field before anything is submitted.
"""

from __future__ import annotations

import hashlib
import itertools
import math

import yaml

from mfi_drake.errors import ConfigError
from mfi_drake.tools.sweep.engine import Point, point_from_config

#: Fields with their own option (a grid over them would be silently overridden).
RESERVED = {"controller": "--controller", "seed": "--seeds", "scenario.name": "--scenario"}
MAX_POINTS = 100_000


def split_values(text: str) -> list[str]:
    """Splits on the commas that are outside brackets, braces and quotes."""
    parts, depth, quote, current = [], 0, None, []
    for char in text:
        if quote:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            parts.append("".join(current))
            current = []
            continue
        current.append(char)
    parts.append("".join(current))
    return [p.strip() for p in parts]


def parse_grid(items: list[str], duration_given: bool = False) -> dict[str, list[str]]:
    """``["a.b=1,2", ...]`` -> ``{"a.b": ["1", "2"]}`` (raw YAML texts), in the given order."""
    grid: dict[str, list[str]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or not all(key.split(".")):
            raise ConfigError("--grid", f"expected dotted.key=v1,v2,..., got {item!r}")
        if key in RESERVED:
            raise ConfigError(f"--grid {key}", f"use {RESERVED[key]} for this field")
        if key == "scenario.duration" and duration_given:
            raise ConfigError(f"--grid {key}", "cannot be swept together with --duration")
        if key in grid:
            raise ConfigError(f"--grid {key}", "given twice: list all its values in one --grid")
        values = split_values(raw)
        if not raw.strip() or any(not v for v in values):
            raise ConfigError(f"--grid {key}", f"needs comma-separated values, got {raw!r}")
        for value in values:
            try:
                yaml.safe_load(value)
            except yaml.YAMLError:
                raise ConfigError(f"--grid {key}", f"value {value!r} is not valid YAML") \
                    from None
        if len(set(values)) != len(values):
            raise ConfigError(f"--grid {key}", f"repeats a value: {values}")
        grid[key] = values
    return grid


def parse_seeds(text: str) -> list[int]:
    """``0:20`` -> 0..19; ``3`` -> [3]; ``1,5,9`` -> [1, 5, 9]."""
    try:
        if ":" in text:
            start, _, stop = text.partition(":")
            seeds = list(range(int(start), int(stop)))
            if not seeds:
                raise ConfigError("--seeds", f"{text!r} is an empty range (start:stop, stop "
                                             "excluded)")
        else:
            seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise ConfigError("--seeds", f"expected start:stop, N or N,M,..., got {text!r}") \
            from None
    if any(seed < 0 for seed in seeds):
        raise ConfigError("--seeds", f"seeds must be >= 0 (got {text!r})")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("--seeds", f"repeats a seed ({text!r})")
    return seeds


def build_points(scenario: str, controllers: list[str], grid: dict[str, list[str]],
                 seeds: list[int], config_file: str | None = None,
                 overrides: list[str] | None = None, duration: float | None = None
                 ) -> list[Point]:
    """Every point of grid x controllers x seeds, each built and validated; a bad value raises
    ConfigError naming its dotted field (and the grid value)."""
    from mfi_drake.run.config import load_run_config

    if not controllers:
        raise ConfigError("--controller", "give at least one")
    if len(set(controllers)) != len(controllers):
        raise ConfigError("--controller", f"repeats a controller: {controllers}")
    count = math.prod(len(values) for values in grid.values()) * len(controllers) * len(seeds)
    if count > MAX_POINTS:  # from the axes' lengths, before the product is built
        raise ConfigError("--grid", f"{count} runs; at most {MAX_POINTS} in one sweep")
    combos = list(itertools.product(*grid.values())) if grid else [()]
    # Each grid value alone first: a bad one is named before the product is built.
    for key, values in grid.items():
        for value in values:
            _load(load_run_config, scenario, config_file, overrides, controllers[0],
                  seeds[0], duration, {key: value})
    points = []
    for index, combo in enumerate(combos):
        raw = dict(zip(grid, combo, strict=True))
        for controller in controllers:
            for seed in seeds:
                config = _load(load_run_config, scenario, config_file, overrides, controller,
                               seed, duration, raw)
                # The swept values as the config holds them (typed: YAML reads 1e5 as text).
                values = {key: field_value(config, key) for key in raw}
                point_id = f"g{index:03d}-{controller}-s{seed:03d}"
                points.append(point_from_config(point_id, config, values))
    return points


def _load(load_run_config, scenario, config_file, overrides, controller, seed, duration,
          raw: dict):
    grid_sets = [f"{key}={text}" for key, text in raw.items()]
    try:
        return load_run_config(scenario, config_file, list(overrides or []) + grid_sets,
                               controller=controller, seed=seed, duration=duration)
    except ConfigError as error:
        if not raw:
            raise
        where = ", ".join(f"{k}={v}" for k, v in raw.items())
        field = error.field.removeprefix("--set ")
        raise ConfigError(field, f"{error.rule} (at --grid {where})") from None


def field_value(config, dotted: str):
    """The value of a dotted field of a config dataclass tree."""
    value = config
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def points_fingerprint(points: list[Point]) -> str:
    """SHA-256 of the points' ids and configs: tells whether a folder holds the same sweep."""
    digest = hashlib.sha256()
    for point in points:
        digest.update(point["id"].encode())
        digest.update(point["config"].encode())
    return digest.hexdigest()
