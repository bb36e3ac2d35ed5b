"""The hardware interface's configuration (``HardwareConfig``), validated before anything runs.

Its defaults are those of drake-franka-driver in torque mode: channels ``PANDA_STATUS`` /
``PANDA_COMMAND``, torque commands without gravity (libfranka adds the robot's) and the external
joint torque with libfranka's sign. The sources and the reasons: docs/design/hardware.md.
"""

import math
from dataclasses import dataclass
from urllib.parse import urlparse

from mfi_drake.errors import check_interval, check_positive, require
from mfi_drake.robot import panda

WRENCH_SOURCES = ("ft_sensor", "joint_torque_external")
GRAVITY_MODELS = ("controller", "G", "RL")
LCM_SCHEMES = ("memq", "tcpq", "udpm", "file")


@dataclass
class HardwareConfig:
    """How the controller talks to a Panda (or a simulated driver) over LCM."""

    # udpm://239.241.129.92:20185?ttl=0 on a robot network, tcpq://127.0.0.1:P through the
    # loopback hub (mfi_drake.hardware.tcpq_hub), memq:// in one process.
    lcm_url: str = "memq://"
    status_channel: str = "PANDA_STATUS"
    command_channel: str = "PANDA_COMMAND"
    # lcmt_force_torque: the wrench the tool exerts on the sensor (tool frame, about its
    # origin, N and N m), what a sensor driver reads.
    ft_channel: str = "FT_SENSOR"
    # ft_sensor (the F/T channel, gravity-compensated and tared here) or joint_torque_external
    # (the status's external joint torque through the Jacobian).
    wrench_source: str = "ft_sensor"
    # joint_torque_external = sign J^T [F_ext; M_ext] for the wrench on the tool: -1 for
    # drake-franka-driver (libfranka's tau_ext_hat_filtered, copied unchanged).
    joint_torque_external_sign: float = -1.0
    period: float = 0.001  # s, controller and command period (libfranka's 1 kHz)
    # False: subtract our model's gravity G^(q), which libfranka adds back; True only for a
    # driver run with --remove_gravity_compensation=true --use_mbp=true.
    command_includes_gravity: bool = False
    # The model whose gravity is subtracted: the run's controller's (inertial set and mass
    # scale), or an inertial set, G or RL.
    gravity_model: str = "controller"
    status_timeout: float = 0.02  # s of wall time without a new status utime: stop
    ft_timeout: float = 0.02  # s of wall time without a new F/T sample (ft_sensor): stop
    first_status_timeout: float = 10.0  # s to wait for the first status (else nothing is sent)
    # s: the F/T samples of the start (at rest, out of contact) averaged and subtracted; 0: none.
    tare_duration: float = 0.1
    # Hz, first-order low-pass of the F/T wrench (0: none): the LCM round trip's step of
    # latency otherwise makes c1 ride its torque-rate limit on case2.
    ft_cutoff_frequency: float = 100.0
    # Simulator.set_target_realtime_rate: 1 on a robot, below 1 only for a rehearsal.
    realtime_rate: float = 1.0
    # Rehearsal only: controller and simulated driver wait for each other's messages
    # (lock-step over the bus) instead of real time.
    paced: bool = False
    lcm_log: bool = True  # also write the LCM traffic to DIR/lcm.log (replayable)

    def validate(self, path: str = "hardware") -> None:
        require(isinstance(self.lcm_url, str) and urlparse(self.lcm_url).scheme in LCM_SCHEMES,
                f"{path}.lcm_url", f"must be an LCM URL with a scheme among {list(LCM_SCHEMES)} "
                f"(got {self.lcm_url!r})")
        require(urlparse(self.lcm_url).scheme != "file", f"{path}.lcm_url",
                "a file:// URL is a log, not a bus")
        for name in ("status_channel", "command_channel", "ft_channel"):
            value = getattr(self, name)
            require(isinstance(value, str) and value != "", f"{path}.{name}",
                    "must be a non-empty channel name")
        require(len({self.status_channel, self.command_channel, self.ft_channel}) == 3,
                f"{path}.command_channel", "status, command and F/T channels must differ")
        require(self.wrench_source in WRENCH_SOURCES, f"{path}.wrench_source",
                f"must be one of {list(WRENCH_SOURCES)} (got {self.wrench_source!r})")
        require(self.joint_torque_external_sign in (1.0, -1.0),
                f"{path}.joint_torque_external_sign", "must be +1 or -1")
        check_positive(self.period, f"{path}.period")
        require(self.period <= 0.01, f"{path}.period", "must be at most 0.01 s")
        require(isinstance(self.command_includes_gravity, bool),
                f"{path}.command_includes_gravity", "must be a bool")
        require(self.gravity_model in GRAVITY_MODELS, f"{path}.gravity_model",
                f"must be one of {list(GRAVITY_MODELS)} (got {self.gravity_model!r})")
        for name in ("status_timeout", "ft_timeout"):
            value = check_positive(getattr(self, name), f"{path}.{name}")
            require(value >= 2 * self.period, f"{path}.{name}",
                    f"must be at least two periods ({2 * self.period:g} s)")
            require(value <= 0.1, f"{path}.{name}",
                    "must be at most 0.1 s (drake-franka-driver's command expiry)")
        check_positive(self.first_status_timeout, f"{path}.first_status_timeout")
        check_interval(self.tare_duration, f"{path}.tare_duration", 0.0, 10.0)
        if self.tare_duration > 0:
            require(self.tare_duration >= self.period, f"{path}.tare_duration",
                    f"must be 0 (no tare) or at least one period ({self.period:g} s)")
        check_positive(self.ft_cutoff_frequency, f"{path}.ft_cutoff_frequency", allow_zero=True)
        if self.ft_cutoff_frequency > 0:
            require(self.ft_cutoff_frequency < 0.5 / self.period, f"{path}.ft_cutoff_frequency",
                    f"must be below the Nyquist frequency {0.5 / self.period:g} Hz")
        require(isinstance(self.realtime_rate, int | float) and math.isfinite(self.realtime_rate)
                and 0.01 <= self.realtime_rate <= 1.0, f"{path}.realtime_rate",
                "must be in [0.01, 1]")
        require(isinstance(self.lcm_log, bool), f"{path}.lcm_log", "must be a bool")
        require(isinstance(self.paced, bool), f"{path}.paced", "must be a bool")


def controller_gravity_model(run_config) -> tuple[str, float]:
    """(inertial set, mass scale) of the model the run's controller computes its gravity with."""
    if run_config.controller == "pd":
        return run_config.pd.controller_model, 1.0
    if run_config.controller == "impedance_classic":
        return run_config.impedance_classic.controller_model, 1.0
    model = run_config.model_reaching
    return model.controller_model, model.mass_scale


def gravity_model_of(config: HardwareConfig, run_config) -> tuple[str, float]:
    """(inertial set, mass scale) whose gravity the interface subtracts from the command."""
    if config.gravity_model == "controller":
        return controller_gravity_model(run_config)
    require(config.gravity_model in panda.INERTIAL_SETS, "hardware.gravity_model",
            f"must be one of {list(GRAVITY_MODELS)}")
    return config.gravity_model, 1.0


def load_hardware_config(overrides: list[str] | None = None, lcm_url: str | None = None,
                         realtime_rate: float | None = None) -> HardwareConfig:
    """``HardwareConfig`` defaults, then ``hardware.key=value`` overrides (the CLI's
    ``--set hardware.status_timeout=0.05``, read as the run config's), ``--lcm-url`` and
    ``--realtime-rate``; validated. Unknown keys and bad values are ConfigErrors naming
    ``hardware.<key>``."""
    from mfi_drake.run.config import merge_yaml, parse_override

    config = HardwareConfig()
    for item in overrides or []:
        _, tree = parse_override(item)
        merge_yaml(config, tree.get("hardware"), "hardware")
    if lcm_url is not None:
        config.lcm_url = lcm_url
    if realtime_rate is not None:
        config.realtime_rate = realtime_rate
    config.validate("hardware")
    return config


def split_overrides(items: list[str]) -> tuple[list[str], list[str]]:
    """(run overrides, ``hardware.*`` overrides) of the CLI's ``--set`` items."""
    hardware = [item for item in items if item.strip().startswith("hardware.")]
    return [item for item in items if item not in hardware], hardware
