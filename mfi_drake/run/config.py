"""The run configuration: one dataclass tree, defaults in code, YAML layered over them.

``load_run_config(scenario, config_file, overrides)`` builds the scenario's defaults, layers
a YAML file and ``dotted.key=value`` overrides over them with
``pydrake.common.yaml.yaml_load_typed`` (unknown keys are errors), then validates every field.
Any problem is a :class:`mfi_drake.errors.ConfigError` naming the field and the rule.
"""


import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from mfi_drake.baselines.impedance import AdmittanceConfig, ImpedanceClassicConfig, ImpedanceConfig
from mfi_drake.baselines.pd import CartesianPdConfig
from mfi_drake.control.compensator import CompensatorConfig
from mfi_drake.control.replanner import ReplannerConfig
from mfi_drake.control.target_model import TargetModelConfig
from mfi_drake.errors import ConfigError, require
from mfi_drake.estimation import RlsConfig
from mfi_drake.model_reaching import ModelReachingConfig
from mfi_drake.scenarios.definitions import SCENARIOS, ScenarioConfig, make_scenario

CONTROLLERS = ("pd", "c1", "c2", "c3", "c4", "impedance_classic")

#: The run's contact-transient default (issue 14, analysis/c1_contact_transient.py), set here
#: over the estimator's own default: ``estimator.contact_samples_on`` 5 (RlsConfig: 10). The
#: force passes 1 N within 1-2 ms of touching at 0.1 m/s; 10 ms of debounce is 1 mm of travel
#: before the estimator, the replanner and the target model know of the contact, and on case1
#: that set c1's first-contact peak (25.8 / 33.8 N on seeds 0 / 1). 3 samples lowered it
#: further but latched inside case2's impact (damping-dominated force) and c1 then lost
#: contact once on every seed; raising the replanner's acceleration bound to the Panda's
#: 13 m/s^2 gave case2 limit cycles (17-24 losses on 3 of 5 seeds). Noise (0.35 N norm) never
#: stays above 1 N for 5 samples.
RUN_ESTIMATOR_DEFAULTS: dict = {"contact_samples_on": 5}
RUN_REPLANNER_DEFAULTS: dict = {}


@dataclass
class RunConfig:
    """Everything one simulation run is made of."""

    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    controller: str = "c1"
    seed: int = 0
    pd: CartesianPdConfig = field(default_factory=CartesianPdConfig)
    estimator: RlsConfig = field(default_factory=lambda: RlsConfig(**RUN_ESTIMATOR_DEFAULTS))
    replanner: ReplannerConfig = field(
        default_factory=lambda: ReplannerConfig(**RUN_REPLANNER_DEFAULTS))
    target_model: TargetModelConfig = field(default_factory=TargetModelConfig)
    compensator: CompensatorConfig = field(default_factory=CompensatorConfig)
    model_reaching: ModelReachingConfig = field(default_factory=ModelReachingConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)          # c3, c4
    admittance: AdmittanceConfig = field(default_factory=AdmittanceConfig)       # c4
    impedance_classic: ImpedanceClassicConfig = field(default_factory=ImpedanceClassicConfig)

    def validate(self) -> None:
        self.scenario.validate("scenario")
        require(self.controller in CONTROLLERS, "controller",
                f"unknown controller {self.controller!r}; choose one of {list(CONTROLLERS)}")
        require(isinstance(self.seed, int) and self.seed >= 0, "seed",
                "must be a non-negative integer")
        self.pd.validate("pd")
        self.estimator.validate("estimator")
        self.replanner.validate("replanner")
        self.target_model.validate("target_model")
        self.compensator.validate("compensator")
        self.model_reaching.validate("model_reaching")
        self.impedance.validate("impedance")
        self.admittance.validate("admittance")
        self.impedance_classic.validate("impedance_classic")


def _parse_override(text: str) -> dict:
    """``a.b.c=value`` -> ``{"a": {"b": {"c": value}}}`` with value read as YAML."""
    if "=" not in text:
        raise ConfigError("--set", f"expected dotted.key=value, got {text!r}")
    key, _, raw = text.partition("=")
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError("--set", f"malformed key {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as error:
        raise ConfigError(key, f"value is not valid YAML ({error})") from None
    tree: dict = {parts[-1]: value}
    for part in reversed(parts[:-1]):
        tree = {part: tree}
    return tree


def _check_keys(data, schema, path: str) -> None:
    """Names the first unknown key with its dotted path (yaml_load_typed's message does not)."""
    if not isinstance(data, dict) or not dataclasses.is_dataclass(schema):
        return
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for key, value in data.items():
        where = f"{path}.{key}" if path else str(key)
        if key not in fields:
            raise ConfigError(where, f"unknown config key; known keys: {sorted(fields)}")
        sub = getattr(schema, key) if not isinstance(schema, type) else None
        if sub is not None and dataclasses.is_dataclass(sub):
            _check_keys(value, sub, where)


def _layer(config: RunConfig, text: str, source: str) -> RunConfig:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        first = str(error).splitlines()[0] if str(error) else "parse error"
        raise ConfigError(source, f"malformed YAML ({first})") from None
    if data is None:
        return config
    if not isinstance(data, dict):
        raise ConfigError(source, "must be a YAML mapping of config keys")
    _check_keys(data, config, "")
    try:
        return yaml_load_typed(schema=RunConfig, data=text, defaults=config)
    except Exception as error:  # yaml_load_typed raises RuntimeError/TypeError/ValueError
        message = " ".join(str(error).split())
        raise ConfigError(source, f"does not match the config schema ({message})") from None


#: The paper's Fig. 8 target model for the incline (DIGEST section 9): from K_d = diag(300,
#: 300, 300, .5, .5, .5), K_f = 0 to K_d = diag(300, 0, 0, .5, .5, .5), K_f = diag(0, -0.5,
#: -0.5, 0, 0, 0). Figs. 4-7 (case1, case2) switch z only: the TargetModelConfig defaults.
INCLINE_KD_CONTACT = [300.0, 0.0, 0.0, 0.5, 0.5, 0.5]
INCLINE_KF_CONTACT = [0.0, -0.5, -0.5, 0.0, 0.0, 0.0]


def default_run_config(scenario: str) -> RunConfig:
    """The defaults of a run on ``scenario``: the scenario's world and the paper's controller
    values for that experiment."""
    config = RunConfig(scenario=make_scenario(scenario))
    if scenario == "incline":
        config.target_model.Kd_contact = list(INCLINE_KD_CONTACT)
        config.target_model.Kf_contact = list(INCLINE_KF_CONTACT)
    return config


def load_run_config(scenario: str, config_file: str | Path | None = None,
                    overrides: list[str] | None = None, controller: str | None = None,
                    seed: int | None = None, duration: float | None = None) -> RunConfig:
    """The effective, validated configuration of a run."""
    require(scenario in SCENARIOS, "--scenario",
            f"unknown scenario {scenario!r}; choose one of {list(SCENARIOS)}")
    config = default_run_config(scenario)
    if config_file is not None:
        path = Path(config_file)
        try:
            text = path.read_text()
        except OSError as error:
            raise ConfigError("--config", f"cannot read {path} ({error.strerror})") from None
        config = _layer(config, text, f"--config {path}")
    for item in overrides or []:
        text = yaml.safe_dump(_parse_override(item))
        config = _layer(config, text, f"--set {item.partition('=')[0]}")
    if controller is not None:
        config.controller = controller
    if seed is not None:
        config.seed = seed
    if duration is not None:
        require(duration > 0, "--duration", f"must be > 0 (got {duration:g})")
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
