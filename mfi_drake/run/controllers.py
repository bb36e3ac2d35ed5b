"""The controller registry: name -> how a run builds that controller from its RunConfig.

Each :class:`ControllerEntry`'s ``make(config, trajectory) -> Diagram`` picks the fields its
controller needs and calls the public ``Make...Controller`` function a script calls; every
Diagram has the port interface of :mod:`mfi_drake.control.interface`. The registry's keys are
the controller names (:data:`CONTROLLER_NAMES`).
"""

from collections.abc import Callable
from dataclasses import dataclass

from pydrake.systems.framework import Diagram

from mfi_drake.baselines.impedance import (
    MakeAdmittanceController,
    MakeImpedanceClassicController,
    MakeImpedanceController,
)
from mfi_drake.baselines.pd import MakePdController
from mfi_drake.control.model_reaching.bounds import sensor_error_bound
from mfi_drake.control.trajectories import DesiredTrajectory
from mfi_drake.control.unified import MakeUnifiedController, UnifiedControllerConfig

#: ``make(config: RunConfig, trajectory: DesiredTrajectory) -> Diagram``.
ControllerFactory = Callable[..., Diagram]


@dataclass(frozen=True)
class ControllerEntry:
    """One controller the CLI offers."""

    name: str
    summary: str
    make: ControllerFactory


def unified_config(config) -> UnifiedControllerConfig:
    """The unified controller's component configs of a RunConfig (shared, not copied)."""
    return UnifiedControllerConfig(
        estimator=config.estimator, replanner=config.replanner,
        target_model=config.target_model, compensator=config.compensator,
        model_reaching=config.model_reaching,
        plant_inertials=config.scenario.station.plant.inertials,
        plant_friction=config.scenario.station.plant.joint_friction,
        sensor_error=sensor_error_bound(config.scenario.station.sensor).tolist())


def _task(config) -> dict:
    return {"q0": config.scenario.q0, "rpy_d": config.scenario.rpy_d}


def _make_c1(config, trajectory: DesiredTrajectory) -> Diagram:
    return MakeUnifiedController(unified_config(config), trajectory=trajectory, replan=True,
                                 **_task(config))


def _make_c2(config, trajectory: DesiredTrajectory) -> Diagram:
    del trajectory
    return MakeUnifiedController(unified_config(config), replan=False, **_task(config))


def _make_c3(config, trajectory: DesiredTrajectory) -> Diagram:
    del trajectory
    return MakeImpedanceController(config.impedance, unified_config(config), **_task(config))


def _make_c4(config, trajectory: DesiredTrajectory) -> Diagram:
    del trajectory
    return MakeAdmittanceController(config.impedance, config.admittance, unified_config(config),
                                    **_task(config))


def _make_pd(config, trajectory: DesiredTrajectory) -> Diagram:
    del trajectory
    return MakePdController(config.pd, config.estimator, **_task(config))


def _make_impedance_classic(config, trajectory: DesiredTrajectory) -> Diagram:
    del trajectory
    return MakeImpedanceClassicController(config.impedance_classic, config.estimator,
                                          x_eq0=config.scenario.motion.waypoints[0],
                                          **_task(config))


REGISTRY: dict[str, ControllerEntry] = {entry.name: entry for entry in (
    ControllerEntry("pd", "gravity-compensated Cartesian PD (smoke-test baseline)", _make_pd),
    ControllerEntry("c1", "the paper's method: RLS + MPC replanner + target model + "
                          "model-reaching law", _make_c1),
    ControllerEntry("c2", "c1 without replanning (x_r = x_d, F_r = F_d)", _make_c2),
    ControllerEntry("c3", "impedance control: c2 with a fixed target model", _make_c3),
    ControllerEntry("c4", "admittance control: impedance filter on a stiff motion loop",
                    _make_c4),
    ControllerEntry("impedance_classic", "Franka's cartesian_impedance_example_controller",
                    _make_impedance_classic),
)}
#: Every controller name, in the CLI's order.
CONTROLLER_NAMES: tuple[str, ...] = tuple(REGISTRY)


def MakeController(config, trajectory: DesiredTrajectory) -> Diagram:
    """The controller Diagram of ``config.controller`` (a registry name) for ``config``."""
    return REGISTRY[config.controller].make(config, trajectory)
