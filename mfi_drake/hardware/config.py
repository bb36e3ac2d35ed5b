"""The hardware interface's configuration (``HardwareConfig``), validated before anything runs.

Defaults match RobotLocomotion's drake-franka-driver (``--control_mode=torque``), as read in its
source (``franka-driver/franka_driver.cc``, commit 0a42044, libfranka 0.9.0 / 0.10.0): channels
``PANDA_STATUS`` / ``PANDA_COMMAND``, a command expiry of 0.1 s on the driver's wall clock (its
``--expire_sec``), torque commands *without* gravity, because libfranka adds the robot's gravity
itself (``command_includes_gravity``), and the external joint torque with libfranka's sign
(``joint_torque_external_sign``).

Not configurable here, but on the driver's command line: in torque mode the driver hands
libfranka ``limit_rate = true`` and ``--low_pass_freq`` (default 30 Hz) as the torque cutoff
(``PandaDriver::ControlLoop``), and libfranka low-passes every torque we send against the last
desired torque and limits its rate to 1000 N m/s (libfranka ``src/control_loop.cpp``,
``ControlLoop::spinControl``). Run the driver with ``--low_pass_freq=1000``
(``franka::kMaxCutoffFrequency``, which disables the filter) to have our torque applied as
sent; the rate limit stays. The simulated driver models neither
(:func:`mfi_drake.hardware.driver.libfranka_torque_filter` is that step, for reference).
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

    lcm_url: str = "memq://"
    """LCM URL: ``udpm://239.241.129.92:20185?ttl=0`` on a robot network, ``tcpq://127.0.0.1:P``
    through a loopback hub (:mod:`mfi_drake.hardware.tcpq_hub`), ``memq://`` in one process."""
    status_channel: str = "PANDA_STATUS"
    command_channel: str = "PANDA_COMMAND"
    ft_channel: str = "FT_SENSOR"
    """lcmt_force_torque channel: the wrench the tool exerts on the sensor, in the tool frame,
    about the tool frame's origin, N and N m (what a sensor driver reads, no compensation)."""
    wrench_source: str = "ft_sensor"
    """``ft_sensor`` (the F/T channel, gravity-compensated and tared here) or
    ``joint_torque_external`` (the status's external joint torque through the Jacobian)."""
    joint_torque_external_sign: float = -1.0
    """``joint_torque_external = sign * J^T [F_ext; M_ext]``, with ``[F_ext; M_ext]`` the wrench
    ON the tool at the tool point (what the interface outputs). -1 for drake-franka-driver: it
    copies libfranka's ``tau_ext_hat_filtered`` unchanged (``franka-driver/franka_driver.cc``,
    ``PandaDriver::PublishRobotState``), which libfranka documents as "the error between tau_J
    and the expected torques given by the robot model" (``include/franka/robot_state.h``): at
    rest ``tau_J - g(q) = -J^T [F_ext; M_ext]``, the torque the robot exerts on its
    environment. The wrench libfranka derives from it agrees: ``O_F_ext_hat_K``: "Forces
    applied by the robot to the environment are positive, while forces applied by the
    environment on the robot are negative" (same file); and Drake's
    ``manipulation/README.md`` lists the Panda's measured external torque as "negated"
    against Drake's convention. +1 for a driver that reports the external wrench's own joint
    torque. The simulated driver publishes the -1 convention. Per the same libfranka comment,
    the estimate excludes "configured end-effector and load": configure the tool in Desk so
    that its weight is not read as contact (nothing here compensates or tares this path)."""
    period: float = 0.001
    """s, controller and command period (libfranka's 1 kHz)."""
    command_includes_gravity: bool = False
    """False (drake-franka-driver's default): subtract our model's gravity torque ``G^(q)`` from
    the controller's torque, since libfranka adds the robot's: "the desired joint torques
    commanded by the user tau_d are directly fed to the robot joints with the additional
    compensation of gravity and motor friction", ``tau_c = tau_d + tau_f + tau_g`` (FCI docs,
    frankaemika/docs ``source/libfranka.rst``, "External controller"). Coriolis is not added
    (libfranka's ``examples/cartesian_impedance_control.cpp`` adds ``model.coriolis`` itself),
    so the controller's Coriolis term stays in the command. libfranka's ``tau_g`` is for the
    arm plus the end effector and load set in Desk (or ``setLoad``): set our tool's mass and
    CoM there (``panda.tool_mass_properties``), else its weight is not held.

    True: send the torque whole, only for a driver run with ``--remove_gravity_compensation=true
    --use_mbp=true``: it then adds Drake's ``CalcGravityGeneralizedForces`` (minus the holding
    torque) of its own model, ``panda_arm.urdf`` without our tool, before libfranka adds
    Franka's (``PandaDriver::DoTorqueControl``), so a tool configured in Desk is held twice.
    Without ``--use_mbp`` that branch adds Franka's ``model.gravity``, itself a holding torque,
    where it means to subtract it: the arm's gravity is then compensated twice."""
    gravity_model: str = "controller"
    """Model whose gravity is subtracted: ``controller`` (the inertial set and mass scale the
    run's controller uses for its own G^, so its gravity term is replaced by libfranka's), or
    an inertial set, ``G`` or ``RL``."""
    status_timeout: float = 0.02
    """s of wall time without a new status (a new ``utime``) after which the run stops."""
    ft_timeout: float = 0.02
    """s of wall time without a new F/T sample (``ft_sensor`` only) after which the run stops."""
    first_status_timeout: float = 10.0
    """s to wait for the first status before the run starts (else it fails, nothing sent)."""
    tare_duration: float = 0.1
    """s: the F/T samples of the first ``tare_duration`` are averaged and subtracted (the
    robot is at rest and out of contact at the start; :mod:`mfi_drake.station.sensor`'s tare). 0:
    none."""
    ft_cutoff_frequency: float = 100.0
    """Hz, first-order low-pass of the F/T wrench (:mod:`mfi_drake.station.sensor`); 0: none.
    100 by default on a robot: the LCM round trip adds one step of latency, and with one step
    c1 on the stiff case2 surface rides its torque-rate limit on 1.37 % of the settled steps
    (a 333 Hz lateral oscillation through the sticking contact and eq. 30's wrench
    feedthrough); the 100 Hz filter removes it (0 %, 10.06 N; README's hardware section,
    ``analysis/delay_oscillation.py``). The simulated station's sensor keeps no filter by
    default (``station.sensor.cutoff_frequency``), so lock-step comparisons with a wired run
    set 0 here."""
    realtime_rate: float = 1.0
    """``Simulator.set_target_realtime_rate``: 1 on a robot; below 1 only for a rehearsal
    against a simulated driver slower than real time (both processes at the same rate)."""
    paced: bool = False
    """Rehearsal only, never on a robot: the controller waits for each new status and the
    simulated driver for each new command (two processes in lock-step over the bus), without
    real-time pacing; for a machine too slow or too loaded to run the simulation in real
    time. The stale-status stop then fires when no status comes for ``first_status_timeout``."""
    lcm_log: bool = True
    """Also write the LCM traffic to ``DIR/lcm.log`` (an LCM event log, replayable)."""

    def validate(self, path: str = "hardware") -> None:
        require(isinstance(self.lcm_url, str) and urlparse(self.lcm_url).scheme in LCM_SCHEMES,
                f"{path}.lcm_url", f"must be an LCM URL with a scheme among {list(LCM_SCHEMES)} "
                f"(got {self.lcm_url!r})")
        if urlparse(self.lcm_url).scheme == "file":
            require(False, f"{path}.lcm_url", "a file:// URL is a log, not a bus")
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
