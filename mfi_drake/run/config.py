"""The run configuration: one dataclass tree, defaults in code, YAML layered over them.

``load_run_config(scenario, config_file, overrides)`` starts from the scenario's file
(:func:`default_run_config`), layers a YAML file and ``dotted.key=value`` overrides over it,
each value read by ``pydrake.common.yaml.yaml_load_typed`` into its field
(:func:`merge_yaml`), then validates every field. Any problem is a
:class:`mfi_drake.errors.ConfigError` naming the dotted field and the rule.
"""

import codecs
import dataclasses
import functools
import reprlib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from mfi_drake.baselines.impedance import AdmittanceConfig, ImpedanceClassicConfig, ImpedanceConfig
from mfi_drake.baselines.pd import CartesianPdConfig
from mfi_drake.control.compensator import CompensatorConfig
from mfi_drake.control.estimator import RlsConfig
from mfi_drake.control.model_reaching import ModelReachingConfig
from mfi_drake.control.replanner import ReplannerConfig
from mfi_drake.control.target_model import TargetModelConfig
from mfi_drake.errors import ConfigError, require, shown
from mfi_drake.run.controllers import CONTROLLER_NAMES
from mfi_drake.run.preflight import MAX_DURATION, SEED_MAX, check_runnable
from mfi_drake.run.safety import SafetyConfig
from mfi_drake.scenarios.definitions import (
    SCENARIOS,
    ScenarioConfig,
    make_scenario,
    scenario_file,
)

#: The controller names, from the registry (:mod:`mfi_drake.run.controllers`).
CONTROLLERS = CONTROLLER_NAMES


@dataclass
class RunConfig:
    """Everything one simulation run is made of."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    controller: str = "c1"
    seed: int = 0
    pd: CartesianPdConfig = field(default_factory=CartesianPdConfig)
    estimator: RlsConfig = field(default_factory=RlsConfig)
    replanner: ReplannerConfig = field(default_factory=ReplannerConfig)
    target_model: TargetModelConfig = field(default_factory=TargetModelConfig)
    compensator: CompensatorConfig = field(default_factory=CompensatorConfig)
    model_reaching: ModelReachingConfig = field(default_factory=ModelReachingConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)          # c3, c4
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)       # c4
    impedance_classic: ImpedanceClassicConfig = field(default_factory=ImpedanceClassicConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)   # the monitor's thresholds

    def validate(self) -> None:
        self.scenario.validate("scenario")
        require(self.controller in CONTROLLERS, "controller",
                f"unknown controller {self.controller!r}; choose one of {list(CONTROLLERS)}")
        require(isinstance(self.seed, int) and self.seed >= 0, "seed",
                "must be a non-negative integer")
        for name in ("pd", "estimator", "replanner", "target_model", "compensator",
                     "model_reaching", "impedance", "admittance", "impedance_classic"):
            getattr(self, name).validate(name)
        for name in ("F1", "F2"):  # eq. (20) has one F1, F2: the law's and (23)'s must agree
            law, compensator = (list(map(float, getattr(c, name)))
                                for c in (self.model_reaching, self.compensator))
            require(law == compensator, f"model_reaching.{name}",
                    f"must equal compensator.{name} (eq. 20 and eq. 23 share one {name}; set "
                    f"both): {law} != {compensator}")
        self.safety.validate("safety")
        check_runnable(self)  # what would make the run impossible or endless


#: A config file or ``--set`` value larger than this is refused before it is parsed (a full
#: dump of the config is about 6 KiB; /dev/zero or a 2.8 MB list would parse for minutes).
MAX_CONFIG_BYTES = 64 * 1024
#: At most this many YAML values are read (aliases can multiply them).
MAX_CONFIG_VALUES = 20_000
#: At most this deep (a config is 6 levels deep; the YAML reader recurses per level).
MAX_CONFIG_DEPTH = 32


def _show(value) -> str:
    text = reprlib.repr(value)  # bounded: a refused value may be a long list
    return text if len(text) <= 60 else text[:57] + "..."


def parse_yaml(text: str, source: str):
    """The YAML value of ``text`` (None if blank), refused as a ConfigError naming ``source``
    if it is malformed, holds more than MAX_CONFIG_VALUES values or is nested deeper than
    MAX_CONFIG_DEPTH levels."""
    try:
        data = yaml.safe_load(text) if text.strip() else None
    except yaml.YAMLError as error:
        first = str(error).splitlines()[0] if str(error) else "parse error"
        raise ConfigError(source, f"malformed YAML ({first})") from None
    except RecursionError:
        raise ConfigError(source, f"is nested deeper than {MAX_CONFIG_DEPTH} levels; a "
                                  "config has 6") from None
    stack, count = [(data, 0)], 0
    while stack:
        node, depth = stack.pop()
        count += 1
        require(count <= MAX_CONFIG_VALUES, source,
                f"holds more than {MAX_CONFIG_VALUES} values; a config has a few hundred")
        require(depth <= MAX_CONFIG_DEPTH, source,
                f"is nested deeper than {MAX_CONFIG_DEPTH} levels; a config has 6")
        children = node.values() if isinstance(node, dict) else node
        if isinstance(node, dict | list):
            stack.extend((child, depth + 1) for child in children)
    return data


@functools.cache
def _holder(hint):
    """A one-field dataclass: what ``yaml_load_typed`` reads a value of type ``hint`` into."""
    return dataclasses.make_dataclass("Value", [("value", hint, field(default=None))])


def _kind(hint) -> str:
    if typing.get_origin(hint) is list:
        return "a list"
    return {float: "a number", int: "an integer", bool: "true or false",
            str: "a string"}.get(hint, f"a {getattr(hint, '__name__', hint)}")


def _typed(hint, value, where: str):
    """``value`` (parsed YAML) as a ``hint``, read by ``yaml_load_typed``; a ConfigError naming
    ``where`` (or the first bad item of a list, ``where[i]``) if it is not one."""
    listed = typing.get_origin(hint) is list
    if listed == isinstance(value, list):
        try:
            data = yaml.safe_dump({"value": value})
            return yaml_load_typed(schema=_holder(hint), data=data).value
        except (RuntimeError, TypeError, ValueError):
            pass
        if listed:
            (item,) = typing.get_args(hint)
            for i, element in enumerate(value):
                _typed(item, element, f"{where}[{i}]")
    raise ConfigError(where, f"must be {_kind(hint)} (got {_show(value)})")


def merge_yaml(target, data, path: str = "") -> None:
    """Layers ``data`` (parsed YAML) over the config dataclass ``target`` in place: a mapping
    over a dataclass field key by key, a list of mappings into a list of dataclasses item by
    item, every other value read by :func:`_typed` into its field. An unknown key or a value
    of the wrong type is a ConfigError naming its dotted path (``path.key``, ``path.key[i]``)."""
    cls = type(target)
    require(isinstance(data, dict), path or "config",
            f"must be a mapping of {cls.__name__} fields (got {_show(data)})")
    hints = typing.get_type_hints(cls)
    for key, value in data.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in hints:
            raise ConfigError(where, f"unknown config key; known keys: {sorted(hints)}")
        hint, current = hints[key], getattr(target, key)
        item = typing.get_args(hint)[0] if typing.get_origin(hint) is list else None
        if dataclasses.is_dataclass(current):
            merge_yaml(current, value, where)
        elif dataclasses.is_dataclass(item) and isinstance(value, list):
            items = [item() for _ in value]
            for i, (element, loaded) in enumerate(zip(value, items, strict=True)):
                merge_yaml(loaded, element, f"{where}[{i}]")
            setattr(target, key, items)
        else:
            setattr(target, key, _typed(hint, value, where))


def parse_override(item: str) -> tuple[str, dict]:
    """``a.b.c=value`` -> ``("a.b.c", {"a": {"b": {"c": value}}})``, the value read as YAML."""
    key, equals, raw = item.partition("=")
    key = key.strip()
    require(bool(equals) and all(key.split(".")), "--set",
            f"expected dotted.key=value, got {item!r}")
    require(len(item.encode()) <= MAX_CONFIG_BYTES, "--set",
            f"a value longer than {MAX_CONFIG_BYTES // 1024} KiB is not read")
    tree = parse_yaml(raw, f"--set {key}")
    for part in reversed(key.split(".")):
        tree = {part: tree}
    return key, tree


def read_config_text(path: Path, option: str = "--config") -> str:
    """The UTF-8 text of a config file, read with a size limit; a clear ConfigError for a
    folder, an unreadable, oversized, binary or UTF-16 file."""
    require(not path.is_dir(), option, f"{path} is a folder, not a YAML file")
    try:
        with open(path, "rb") as handle:
            data = handle.read(MAX_CONFIG_BYTES + 1)
    except OSError as error:
        raise ConfigError(option, f"cannot read {path} ({error.strerror})") from None
    require(len(data) <= MAX_CONFIG_BYTES, option,
            f"{path} is larger than {MAX_CONFIG_BYTES // 1024} KiB (a full config is about "
            "6 KiB): not read")
    require(not data.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)), option,
            f"{path} is UTF-16 text; save it as UTF-8")
    require(b"\x00" not in data, option,
            f"{path} is a binary file (it holds NUL bytes), not YAML text")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise ConfigError(option, f"{path} is not UTF-8 text (byte {error.start}: "
                                  f"{data[error.start:error.start + 1]!r})") from None


def default_run_config(scenario: str) -> RunConfig:
    """The defaults of a run on ``scenario``: its file's scenario, and the paper's controller
    values for that experiment (the file's ``run`` section, if any)."""
    config = RunConfig(scenario=make_scenario(scenario))
    document = parse_yaml(scenario_file(scenario).read_text(), str(scenario_file(scenario)))
    merge_yaml(config, document.get("run", {}))
    return config


def _check_flags(seed: int | None, duration: float | None) -> None:
    """The ranges of ``--seed`` and ``--duration``, checked before any layer is read."""
    if seed is not None:
        require(seed >= 0, "--seed", f"must be >= 0 (got {seed})")
        require(seed <= SEED_MAX, "--seed", f"must be <= {SEED_MAX}, the 32-bit seed of Drake's "
                                            f"RandomGenerator (got {seed})")
    if duration is not None:
        require(duration > 0, "--duration", f"must be > 0 (got {shown(duration)})")
        require(duration <= MAX_DURATION, "--duration",
                f"must be <= {MAX_DURATION:g} s of simulated time (got {shown(duration)})")


def load_run_config(scenario: str, config_file: str | Path | None = None,
                    overrides: list[str] | None = None, controller: str | None = None,
                    seed: int | None = None, duration: float | None = None) -> RunConfig:
    """The effective, validated configuration of a run."""
    require(scenario in SCENARIOS, "--scenario",
            f"unknown scenario {scenario!r}; choose one of {list(SCENARIOS)}")
    _check_flags(seed, duration)
    config = default_run_config(scenario)
    if config_file is not None:
        path = Path(config_file)
        data = parse_yaml(read_config_text(path), f"--config {path}")
        if data is not None:
            require(isinstance(data, dict), f"--config {path}",
                    "must be a YAML mapping of config keys")
            merge_yaml(config, data)
    flags = {"controller": ("--controller", controller), "seed": ("--seed", seed),
             "scenario.duration": ("--duration", duration)}
    for item in overrides or []:
        key, tree = parse_override(item)
        flag, given = flags.get(key, (None, None))
        if given is not None:
            value = tree
            for part in key.split("."):
                value = value[part]
            require(value == given, f"--set {key}",
                    f"{value!r} conflicts with {flag} {given!r}, which would replace it: give "
                    "one of the two")
        merge_yaml(config, tree)
    if controller is not None:
        config.controller = controller
    if seed is not None:
        config.seed = seed
    if duration is not None:
        config.scenario.duration = float(duration)
    require(config.scenario.name == scenario, "scenario.name",
            f"must match --scenario ({scenario!r}); got {config.scenario.name!r}")
    config.validate()
    return config


def dump_run_config(config: RunConfig) -> str:
    """The configuration as YAML (loadable again with ``--config``)."""
    return yaml_dump_typed(config)


def config_as_dict(config: RunConfig) -> dict:
    """Plain nested dict (for run.json)."""
    return dataclasses.asdict(config)
