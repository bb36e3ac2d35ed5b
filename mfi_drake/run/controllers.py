"""Controller builders: each wires one controller between the station and the desired
trajectory in a DiagramBuilder and returns the output ports of the signals it logs.

A builder has the signature ``build(builder, station, desired, trajectory, config) ->
dict[str, OutputPort]``; it must connect the station's ``actuation`` input and return at least
``tau``. Log names it may return (see :data:`mfi_drake.run.simulation.LOG_SIGNALS`): ``x_r``,
``F_r``, ``Ke_hat``, ``De_hat``, ``xe_hat``, ``in_contact``, ``s``, ``z``, ``Md``, ``Dd``,
``Kd``, ``Kf``. Signals a controller does not have are logged as NaN.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort

from mfi_drake.baselines.pd import CartesianPdController
from mfi_drake.control.estimator import AddRlsEnvironmentEstimator
from mfi_drake.robot import panda

ControllerBuilder = Callable[..., dict[str, OutputPort]]


def desired_rotation(config) -> np.ndarray:
    """R_WD of the scenario's desired tool orientation (roll-pitch-yaw, rad)."""
    return RotationMatrix(RollPitchYaw(config.scenario.rpy_d)).matrix()


def initial_torque(q0, inertials: str) -> np.ndarray:
    """Gravity-holding torque at q0 from the given model (the controller's first held torque)."""
    plant = panda.MakeControllerPlant(inertials)
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(q0, dtype=float))
    return -plant.CalcGravityGeneralizedForces(context)


def AddPdController(builder: DiagramBuilder, station: Diagram, desired, trajectory,
                    config) -> dict[str, OutputPort]:
    """Baseline ``pd``: gravity-compensated Cartesian PD following x_d."""
    del trajectory
    pd = builder.AddNamedSystem("pd_controller", CartesianPdController(
        config.pd, desired_rotation(config), np.asarray(config.scenario.q0),
        initial_torque(config.scenario.q0, config.pd.controller_model)))
    builder.Connect(station.GetOutputPort("state"), pd.GetInputPort("state"))
    builder.Connect(desired.GetOutputPort("x_d"), pd.GetInputPort("x_d"))
    builder.Connect(desired.GetOutputPort("xd_d"), pd.GetInputPort("xd_d"))
    builder.Connect(pd.GetOutputPort("tau"), station.GetInputPort("actuation"))
    ports = {"tau": pd.GetOutputPort("tau")}
    ports.update(AddEstimatorObserver(builder, station, config))
    return ports


def AddEstimatorObserver(builder: DiagramBuilder, station: Diagram,
                         config) -> dict[str, OutputPort]:
    """The RLS estimator as an observer (logged, not used): baselines log Ke_hat etc. too."""
    estimator = AddRlsEnvironmentEstimator(builder, config.estimator)
    for name in ("tool_position", "tool_velocity", "F_ext"):
        builder.Connect(station.GetOutputPort(name), estimator.GetInputPort(name))
    return {name: estimator.GetOutputPort(name)
            for name in ("Ke_hat", "De_hat", "xe_hat", "in_contact")}


def controller_builders() -> dict[str, ControllerBuilder]:
    """Name -> builder of every controller the CLI offers."""
    builders: dict[str, ControllerBuilder] = {"pd": AddPdController}
    from mfi_drake.control import unified  # the paper's controllers c1, c2

    builders.update(unified.BUILDERS)
    from mfi_drake.baselines import impedance as baselines  # c3, c4, impedance_classic

    builders.update(baselines.BUILDERS)
    return builders
