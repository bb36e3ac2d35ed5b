"""The paper's unified controller, wired: c1 (with trajectory adaptation) and c2 (without).

c1: RLS environment estimator (10)-(14) -> MPC replanner (15)-(16) -> time-varying target
model (17) -> dynamic compensator (19), (23) -> robust model-reaching torque law (20),
(25)-(27), (30). c2 is the same without replanning: ``x_r = x_d``, ``F_r = F_d`` (the estimator
still drives the target model's switch). :func:`MakeUnifiedController` returns it as a Diagram
with the fixed port interface of :mod:`mfi_drake.control.interface`; its subsystems are named
``estimator``, ``replanner`` (c1 only), ``target_model``, ``compensator`` and ``controller``.
c1's replanner previews the desired trajectory over its horizon, so it is given the
:class:`~mfi_drake.control.trajectories.DesiredTrajectory` the ``x_d``... inputs come from.
"""

from dataclasses import dataclass, field

from pydrake.systems.framework import Diagram, DiagramBuilder, System
from pydrake.systems.primitives import Demultiplexer

from mfi_drake.control.compensator import CompensatorConfig, DynamicCompensator
from mfi_drake.control.estimator import RlsConfig, RlsEnvironmentEstimator
from mfi_drake.control.interface import (
    ESTIMATOR_OUTPUTS,
    ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER,
    ConnectEstimator,
    ControllerDiagramBuilder,
)
from mfi_drake.control.model_reaching import (
    AddRobustModelReachingController,
    ModelReachingConfig,
)
from mfi_drake.control.replanner import ReplannerConfig, TrajectoryReplanner
from mfi_drake.control.target_model import (
    TargetModelConfig,
    TargetModelScheduler,
    admitted_in_full_at,
    force_controlled_axes,
    pure_force_axes,
    switching_force_gain,
)
from mfi_drake.control.trajectories import DesiredTrajectory
from mfi_drake.errors import ConfigError

TARGET_MODEL_PORTS = ("Md", "Dd", "Kd", "Kf")
#: The replanner's ``reference`` output (12) split, in order.
REFERENCE_PORTS = ("x_r", "xd_r", "xdd_r", "F_r")


ERROR_PORTS = ("e_pr", "e_pr_dot", "e_fr")


def ConnectCompensatorLoop(builder: DiagramBuilder, controller, compensator,
                           target_model) -> None:
    """Wires the loop of (19)-(20): the controller's ``errors`` (18, ``[e_pr; e_pr'; e_fr]``,
    split by a C++ ``Demultiplexer`` named ``errors_split``) and the target model's matrices
    into the compensator, its ``z`` and ``z_dot`` back into the controller."""
    demux = builder.AddNamedSystem("errors_split", Demultiplexer([6, 6, 6]))
    builder.Connect(controller.GetOutputPort("errors"), demux.get_input_port(0))
    for i, name in enumerate(ERROR_PORTS):
        builder.Connect(demux.get_output_port(i), compensator.GetInputPort(name))
    for name in TARGET_MODEL_PORTS:
        builder.Connect(target_model.GetOutputPort(name), compensator.GetInputPort(name))
    for name in ("z", "z_dot"):
        builder.Connect(compensator.GetOutputPort(name), controller.GetInputPort(name))


#: c2's reference: the desired motion and force inputs (``x_r = x_d``, ``F_r = F_d``).
DESIRED_REFERENCE = {"x_r": "x_d", "xd_r": "xd_d", "xdd_r": "xdd_d", "F_r": "F_d"}


@dataclass
class UnifiedControllerConfig:
    """The configs of the unified controller's components (the paper's values by default);
    the fields are those of the same names in :class:`mfi_drake.run.config.RunConfig`."""

    estimator: RlsConfig = field(default_factory=RlsConfig)
    replanner: ReplannerConfig = field(default_factory=ReplannerConfig)
    target_model: TargetModelConfig = field(default_factory=TargetModelConfig)
    compensator: CompensatorConfig = field(default_factory=CompensatorConfig)
    model_reaching: ModelReachingConfig = field(default_factory=ModelReachingConfig)
    # The plant (27)'s measured model-error bounds are computed against: its inertial set
    # ("G" or "RL") and whether it has joint friction (a run takes them from its station).
    plant_inertials: str = "G"
    plant_friction: bool = False
    # N, N m per axis: the force sensor's error bound in delta_F of (27); None: 0.
    sensor_error: list[float] | None = None

    def validate(self, path: str = "") -> None:
        prefix = f"{path}." if path else ""
        self.estimator.validate(f"{prefix}estimator")
        self.replanner.validate(f"{prefix}replanner")
        self.target_model.validate(f"{prefix}target_model")
        self.compensator.validate(f"{prefix}compensator")
        self.model_reaching.validate(f"{prefix}model_reaching")


def AddUnifiedControllerSystems(cb: ControllerDiagramBuilder, config: UnifiedControllerConfig,
                                *, trajectory: DesiredTrajectory | None = None, q0=None,
                                rpy_d=None, replan: bool = True, estimator: System | None = None,
                                reference: dict | None = None, force_axes=None) -> None:
    """Adds c1 (``replan=True``) or c2 to the controller builder ``cb`` and exports its
    outputs (:func:`MakeUnifiedController` for the arguments).

    ``force_axes`` (6 bools; default the target model's ``force_controlled_axes``): the axes
    whose measured force the torque law cancels and whose plan the replanner conforms to the
    estimate; c4 passes its admittance filter's. ``reference`` (only with ``replan=False``)
    maps ``x_r, xd_r, xdd_r, F_r`` to an output port of ``cb`` or to the name of a controller
    input (default :data:`DESIRED_REFERENCE`)."""
    if replan and reference is not None:
        raise ConfigError("reference", "is the replanner's when replan=True")
    if replan and not isinstance(trajectory, DesiredTrajectory):
        raise ConfigError("trajectory", "c1's replanner previews the desired trajectory: "
                                        "give the DesiredTrajectory the x_d... inputs come from")
    if force_axes is None:
        force_axes = force_controlled_axes(config.target_model)
    force_axes = [bool(a) for a in force_axes]
    if len(force_axes) != 6:
        raise ConfigError("force_axes", f"must have 6 entries (got {len(force_axes)})")
    if estimator is None:
        estimator = RlsEnvironmentEstimator(config.estimator)
    estimator = cb.AddNamedSystem("estimator", estimator)
    ConnectEstimator(cb, estimator, tuple(ESTIMATOR_OUTPUTS) if replan
                     else ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER)

    replanner = None
    if replan:
        replanner, reference = _AddReplanner(cb, config, trajectory, estimator, force_axes)
    elif reference is None:
        reference = DESIRED_REFERENCE

    target_model = cb.AddNamedSystem("target_model", TargetModelScheduler(config.target_model))
    cb.builder.Connect(estimator.GetOutputPort("Ke_hat"), target_model.GetInputPort("Ke_hat"))
    cb.builder.Connect(estimator.GetOutputPort("in_contact"),
                       target_model.GetInputPort("in_contact"))
    if replanner is not None:  # (15)'s position weights follow the target model's K_d,
        # the held motion axes its switch (K_f)
        cb.builder.Connect(target_model.GetOutputPort("Kd"), replanner.GetInputPort("Kd"))
        cb.builder.Connect(target_model.GetOutputPort("Kf"), replanner.GetInputPort("Kf"))
        cb.builder.Connect(estimator.GetOutputPort("in_contact"),
                           replanner.GetInputPort("in_contact"))

    controller, compensator = _AddLawAndCompensator(cb, config, target_model, estimator,
                                                    reference, force_axes, q0, rpy_d)

    cb.ExportOutput(controller.GetOutputPort("tau"), "tau")
    for name in ("x_r", "F_r", "xd_r"):
        source = reference[name]
        cb.ExportOutput(cb.InputAsOutput(source) if isinstance(source, str) else source, name)
    for name in ESTIMATOR_OUTPUTS_WITHOUT_REPLANNER:
        cb.ExportOutput(estimator.GetOutputPort(name), name)
    cb.ExportOutput(controller.GetOutputPort("s"), "s")
    cb.ExportOutput(compensator.GetOutputPort("z"), "z")
    for name in TARGET_MODEL_PORTS:
        cb.ExportOutput(target_model.GetOutputPort(name), name)


def _AddReplanner(cb: ControllerDiagramBuilder, config: UnifiedControllerConfig, trajectory,
                  estimator, force_axes) -> tuple[System, dict]:
    """c1's MPC replanner (15)-(16), fed by the estimator; returns it and the reference ports
    (``x_r, xd_r, xdd_r, F_r``) split from its output."""
    tm = config.target_model
    # The held motion axes are the compensator's (docs/design/compensator.md): translational,
    # K_f^force = 0, on a target model that switches.
    Kf_force = switching_force_gain(tm.Kf, tm.Kf_contact)
    replanner = cb.AddNamedSystem(
        "replanner", TrajectoryReplanner(
            config.replanner, trajectory, force_axes=force_axes[:3],
            pure_force_axes=pure_force_axes(tm)[:3],
            held_axes=None if Kf_force is None else [k == 0.0 for k in Kf_force[:3]],
            Kf_force=Kf_force))
    for name in ("tool_position", "tool_velocity"):
        cb.ConnectInput(name, replanner.GetInputPort(name))
    # (15)-(16) plan with the last contact's estimate and the push direction at its onset.
    for source, name in (("Ke_last", "Ke_hat"), ("De_last", "De_hat"), ("xe_hat", "xe_hat"),
                         ("push_sign", "push_sign")):
        cb.builder.Connect(estimator.GetOutputPort(source), replanner.GetInputPort(name))
    split = cb.AddNamedSystem("reference_split", Demultiplexer([3, 3, 3, 3]))
    cb.builder.Connect(replanner.GetOutputPort("reference"), split.get_input_port(0))
    return replanner, {name: split.get_output_port(i) for i, name in enumerate(REFERENCE_PORTS)}


def _AddLawAndCompensator(cb: ControllerDiagramBuilder, config: UnifiedControllerConfig,
                          target_model, estimator, reference: dict, force_axes, q0, rpy_d):
    """The torque law (25)-(30) on ``reference`` and the compensator (19)-(24), wired to each
    other, to the target model and to the estimator's contact flag; returns
    ``(controller, compensator)``."""
    tm = config.target_model
    # Only a target model that switches (K_f != K_f,contact somewhere) has a motion phase in
    # contact: c3's fixed impedance and c4's inner free-space model keep the full cancellation.
    switching = switching_force_gain(tm.Kf, tm.Kf_contact)
    admits = config.model_reaching.external_force == "force_axes" and \
        switching is not None and config.model_reaching.force_admission == "target_model"
    controller = AddRobustModelReachingController(
        cb.builder, config.model_reaching, q0=q0, rpy_d=rpy_d,
        plant_inertials=config.plant_inertials, plant_friction=config.plant_friction,
        name="controller", sensor_error=config.sensor_error, force_axes=force_axes,
        Kf_force=switching if admits else None,
        admitted_in_full=admitted_in_full_at(config.model_reaching.force_admission_time, tm))
    if admits:
        cb.builder.Connect(target_model.GetOutputPort("Kf"), controller.GetInputPort("Kf"))
    cb.builder.Connect(estimator.GetOutputPort("in_contact"),
                       controller.GetInputPort("in_contact"))
    for name in ("state", "F_ext", "M_ext"):
        cb.ConnectInput(name, controller.GetInputPort(name))
    for name, source in reference.items():
        if isinstance(source, str):
            cb.ConnectInput(source, controller.GetInputPort(name))
        else:
            cb.builder.Connect(source, controller.GetInputPort(name))
    # (19) held on the pure motion axes in step with the switch (docs/design/compensator.md);
    # a target model without a switch (c3) has no contact phase to follow.
    compensator = cb.AddNamedSystem("compensator", DynamicCompensator(
        config.compensator, Kf_force=switching))
    ConnectCompensatorLoop(cb.builder, controller, compensator, target_model)
    return controller, compensator


def MakeUnifiedController(config: UnifiedControllerConfig | None = None, *,
                          trajectory: DesiredTrajectory | None = None, q0=None, rpy_d=None,
                          replan: bool = True, estimator: System | None = None,
                          name: str | None = None) -> Diagram:
    """The paper's controller as a Diagram: c1 (``replan=True``) or c2 (``replan=False``).

    ``config`` (the paper's values by default), ``trajectory`` (c1: the desired trajectory
    the replanner previews), ``q0`` (7, rad: the expected start; the first held torque is
    the model's gravity there), ``rpy_d`` (3, rad: the tool orientation reference),
    ``estimator`` (a System with the estimator's ports, in place of the RLS), ``name``
    (default ``c1`` / ``c2``)."""
    config = config if config is not None else UnifiedControllerConfig()
    config.validate()
    cb = ControllerDiagramBuilder(name or ("c1" if replan else "c2"))
    AddUnifiedControllerSystems(cb, config, trajectory=trajectory, q0=q0, rpy_d=rpy_d,
                                replan=replan, estimator=estimator)
    return cb.Build()
