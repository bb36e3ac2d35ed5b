"""The robust model-reaching controller as a Drake system, (20) and (25)-(30):
:class:`RobustModelReachingController` and :func:`AddRobustModelReachingController`.

The equations are :mod:`.equations`, called through the compiled :mod:`._kernels` on the
controller's model as a :class:`mfi_drake.robot.chain_dynamics.SerialChain` (kinematics, exact
``J'``, Newton-Euler). One ``motion`` cache entry per context (the kinematics, ``J+`` and
``e_pr, e_pr', s`` at the state) serves the outputs and the update. The commanded torque is
discrete state (zero-order hold), set at initialization to the model's gravity torque; a
non-finite torque is never commanded (the previous one is held and counted), then the rate
and torque limits apply. Timing against the plant's step and the one-sample delay of a real
robot: docs/design/model_reaching.md.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem, ValueProducer

from mfi_drake.control.model_reaching._kernels import (
    MOTION,
    OK,
    error_vector_kernel,
    motion_kernel,
    new_motion,
    pack_gains,
    torque_step_kernel,
)
from mfi_drake.control.model_reaching.bounds import BOUND_NAMES, measure_model_error_bounds
from mfi_drake.control.model_reaching.config import ModelReachingConfig
from mfi_drake.errors import check_interval, check_vector, require
from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain

__all__ = ["AddRobustModelReachingController", "RobustModelReachingController"]

INPUT_PORTS = (("state", 14), ("x_r", 3), ("xd_r", 3), ("xdd_r", 3), ("F_r", 3),
               ("F_ext", 3), ("M_ext", 3), ("z", 6), ("z_dot", 6))


def _serial_chain(plant: MultibodyPlant) -> SerialChain:
    """The controller's model as a chain of 7 revolute joints carrying the tool frame."""
    try:
        chain = SerialChain.from_plant(plant, tool_frame=panda.TOOL_TIP_FRAME)
    except (ValueError, RuntimeError) as error:
        require(False, "model_reaching.plant", f"must be a serial chain of revolute joints "
                f"carrying {panda.TOOL_TIP_FRAME!r} ({error})")
    require(chain.n == 7, "model_reaching.plant", "must be a chain of 7 revolute joints")
    return chain


def _model_error_bounds(c: ModelReachingConfig, q0, plant_inertials, plant_friction,
                        sensor_error) -> dict:
    """The bounds of (27): measured against the simulated robot around ``q0`` (:mod:`.bounds`)
    or the config's fixed numbers, with their source."""
    if c.bounds == "measured":
        bounds = measure_model_error_bounds(
            c.controller_model, c.mass_scale, c.friction_compensation, plant_inertials,
            plant_friction, panda.Q_HOME if q0 is None else q0, samples=c.bounds_samples,
            q_spread=c.bounds_q_spread, v_max_fraction=c.bounds_v_fraction,
            sigma_threshold=c.sigma_threshold, axis_weight=c.robust_axis_scale,
            sensor_error=sensor_error)
        if bounds["samples_near_singular"] < c.bounds_samples:
            return bounds
        reason = "fixed: every sampled configuration is near-singular"
    else:
        reason = "fixed"
    return {"delta_MO": c.delta_MO, "delta_CO": c.delta_CO, "delta_GO": c.delta_GO,
            "delta_F": c.delta_F, "source": reason}


def _initial_pose_and_torque(plant: MultibodyPlant, q, tau_max):
    """``R_WT`` (3, 3) of the tool frame and the model's gravity torque ``G^(q)`` clipped to
    the torque limits (N m), at the joint positions ``q``, from Drake's plant of the model."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    R_WT = plant.GetFrameByName(panda.TOOL_TIP_FRAME).CalcPoseInWorld(context).rotation()
    tau_g = -plant.CalcGravityGeneralizedForces(context)
    return R_WT.matrix(), np.clip(tau_g, -tau_max, tau_max)


class _Motion:
    """Value of the ``motion`` cache entry: the motion record ``buf``
    (:data:`._kernels.MOTION`), its fields as attributes (views)."""

    def __init__(self):
        self.buf = new_motion()
        for name in MOTION.names:
            setattr(self, name, self.buf[name][0])

    def __deepcopy__(self, memo):  # a context clone: a new record (the views follow it)
        copy = _Motion()
        copy.buf[:] = self.buf
        return copy

    __copy__ = __deepcopy__


class RobustModelReachingController(LeafSystem):
    """The robust model-reaching controller, (20), (26), (27), (30), Theorem 2.

    .. pydrake_system::

        name: RobustModelReachingController
        input_ports:
        - state
        - x_r
        - xd_r
        - xdd_r
        - F_r
        - F_ext
        - M_ext
        - z
        - z_dot
        - Kf (optional)
        - in_contact (optional)
        output_ports:
        - tau
        - e_pr
        - s
        - errors

    Inputs: ``state`` (14, q and v), ``x_r, xd_r, xdd_r`` (3 each, the replanner's reference,
    m, m/s, m/s^2), ``F_r`` (3, N), ``F_ext`` (3, N, force on the tool at T, W), ``M_ext``
    (3, N m, about T), ``z`` and ``z_dot`` (6 each, the compensator's), ``Kf`` (6, the
    target model's current ``K_f``, when ``Kf_force`` is given), ``in_contact`` (1, the
    estimator's flag; unconnected: no contact nulling). Outputs: ``tau`` (7, N m,
    discrete state), ``e_pr`` (6), ``s`` (6, (20)), ``errors`` (18, ``[e_pr; e_pr';
    F_ext - F_r; M_ext]``, the compensator's feed). ``e_pr`` and ``errors`` depend on neither
    ``z`` nor ``z_dot`` and ``s`` not on ``z_dot``: the loop through the compensator is not
    algebraic. Discrete state: ``tau`` (7), ``status`` (1: non-finite torques rejected),
    ``R_d`` (9, the orientation reference, row-major), ``F_null`` (3, N, the contact
    nulling's push taken back, :func:`.equations.contact_nulling_step`).
    """

    def __init__(self, config: ModelReachingConfig | None = None,
                 plant: MultibodyPlant | None = None, *, q0=None, rpy_d=None,
                 plant_inertials: str = "G", plant_friction: bool = False,
                 sensor_error=None, force_axes=None, Kf_force=None, admitted_in_full=1.0):
        """``config`` (validated here); ``plant``: the controller's model (default
        ``panda.MakeControllerPlant(config.controller_model, config.mass_scale)``); ``q0``
        (7, rad): the expected initial configuration (the default torque ``G^(q0)`` and, with
        ``orientation_reference = "initial"``, the default ``R_d``); ``rpy_d`` (3, rad): a
        fixed tool orientation reference replacing ``tool_down``; ``plant_inertials``,
        ``plant_friction``, ``sensor_error`` (6, N and N m): the simulated robot and the
        force sensor's error bound the measured bounds of (27) are taken against
        (:mod:`.bounds`); ``force_axes`` (6 bools): the axes whose measured force the law
        cancels (:func:`.equations.cancellation_mask`); ``Kf_force`` (6): the target model's
        force gains, given: a ``Kf`` input scales that cancellation by
        :func:`.equations.force_admission`, in full once the switch's progress reaches
        ``admitted_in_full`` (:func:`mfi_drake.control.target_model.admitted_in_full_at`)."""
        super().__init__()
        self._config = c = config if config is not None else ModelReachingConfig()
        c.validate("model_reaching")
        self._plant = plant if plant is not None else panda.MakeControllerPlant(
            c.controller_model, c.mass_scale)
        require(self._plant.is_finalized() and self._plant.num_velocities() == 7,
                "model_reaching.plant", "must be a finalized plant of the 7-joint arm alone")
        self._chain = _serial_chain(self._plant)
        self._bounds = _model_error_bounds(c, q0, plant_inertials, plant_friction,
                                           sensor_error)
        self._Kf_force = (None if Kf_force is None
                          else check_vector(Kf_force, "model_reaching.Kf_force", 6))
        admitted_in_full = check_interval(admitted_in_full, "model_reaching.admitted_in_full",
                                          0.0, 1.0, low_open=True)
        self._gains = pack_gains(c, [float(self._bounds[n]) for n in BOUND_NAMES], force_axes,
                                 self._Kf_force, admitted_in_full)
        self._tau_max = np.asarray(c.tau_max, float)
        self._nulling = c.contact_nulling_rate > 0.0 and bool(
            np.any(self._gains[0]["cancel"][:3] == 0.0))
        self._zero6, self._zero7 = np.zeros(6), np.zeros(7)
        self._tau_raw = np.zeros(7)  # scratch of the update: written before it is read
        self._declare_inputs()
        self._declare_state(*self._default_state(q0, rpy_d))
        self._declare_outputs()

    def _default_state(self, q0, rpy_d) -> tuple[np.ndarray, np.ndarray]:
        """The default torque (``G^(q0)``, else 0) and ``R_d`` (3, 3)."""
        c = self._config
        if rpy_d is not None:
            rpy = check_vector(rpy_d, "model_reaching.rpy_d", 3)
        else:
            rpy = np.array([np.pi, 0.0, c.tool_down_yaw])
        R_d0 = RollPitchYaw(rpy).ToRotationMatrix().matrix()
        if q0 is None:
            return np.zeros(7), R_d0
        R_WT, tau0 = _initial_pose_and_torque(
            self._plant, check_vector(q0, "model_reaching.q0", 7), self._tau_max)
        return tau0, R_WT if c.orientation_reference == "initial" else R_d0

    def _declare_inputs(self) -> None:
        self._ports = {name: self.DeclareVectorInputPort(name, size)
                       for name, size in INPUT_PORTS}
        self._state_port = self._ports["state"]
        self._Kf_port = (None if self._Kf_force is None
                         else self.DeclareVectorInputPort("Kf", 6))
        # optional: without it the contact nulling stays off
        self._contact_port = self.DeclareVectorInputPort("in_contact", 1)

    def _declare_state(self, tau0, R_d0) -> None:
        self._tau_index = self.DeclareDiscreteState(tau0)
        self._status_index = self.DeclareDiscreteState(1)
        self._R_d_index = self.DeclareDiscreteState(R_d0.reshape(-1))
        self._null_index = self.DeclareDiscreteState(3)
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=self._config.period, offset_sec=0.0, update=self._update)
        self.DeclareInitializationDiscreteUpdateEvent(update=self._initialize)

    def _declare_outputs(self) -> None:
        def tickets(*names):
            return {self.input_port_ticket(self._ports[n].get_index()) for n in names} | {
                self.discrete_state_ticket(self._R_d_index)}

        motion = tickets("state", "x_r", "xd_r", "z")
        self._motion_entry = self.DeclareCacheEntry(
            "motion", ValueProducer(allocate=lambda: AbstractValue.Make(_Motion()),
                                    calc=self._calc_motion), motion)
        self.DeclareStateOutputPort("tau", self._tau_index)
        self.DeclareVectorOutputPort("e_pr", 6, self._calc_e_pr,
                                     prerequisites_of_calc=tickets("state", "x_r"))
        self.DeclareVectorOutputPort("s", 6, self._calc_s, prerequisites_of_calc=motion)
        self.DeclareVectorOutputPort(
            "errors", 18, self._calc_errors,
            prerequisites_of_calc=tickets("state", "x_r", "xd_r", "F_ext", "F_r", "M_ext"))

    # -- accessors -----------------------------------------------------------------------------
    @property
    def plant(self) -> MultibodyPlant:
        """The controller's model plant (continuous, arm alone)."""
        return self._plant

    @property
    def cancelled_axes(self) -> np.ndarray:
        """``P`` of (25)/(30) (6 floats, translation then rotation): 1 on the axes whose
        measured ``[F_ext; M_ext]`` the law cancels."""
        return self._gains[0]["cancel"].copy()

    def nonfinite_count(self, context) -> int:
        """How many updates produced a non-finite torque (and held the previous one)."""
        return int(context.get_discrete_state(self._status_index).GetAtIndex(0))

    @property
    def model_error_bounds(self) -> dict:
        """The bounds of (27) the law uses (``delta_MO, delta_CO, delta_GO, delta_F``) and
        their source ("measured": how; "fixed": the config's numbers)."""
        return dict(self._bounds)

    def run_metrics(self, context) -> dict:
        """For run.json: torques rejected as non-finite and the model-error bounds of (27)."""
        return {"rejected_torques": self.nonfinite_count(context),
                "model_error_bounds": self.model_error_bounds}

    # -- the shared motion evaluation and the output callbacks ---------------------------------
    def _calc_motion(self, context, value):
        p = self._ports
        self._fill_motion(p["state"].Eval(context), p["x_r"].Eval(context),
                          p["xd_r"].Eval(context), p["z"].Eval(context),
                          context.get_discrete_state(self._R_d_index).get_value(),
                          value.get_mutable_value())

    def switching_variable_series(self, context, x: np.ndarray, x_r: np.ndarray,
                                  xd_r: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``s`` (N, 6) of (20) at each row of logged inputs (state (N, 14), ``x_r``, ``xd_r``
        (N, 3), ``z`` (N, 6)) with the orientation reference ``R_d`` of ``context``: the ``s``
        output's own computation, for a run that logs these inputs instead of ``s``."""
        R_d = np.array(context.get_discrete_state(self._R_d_index).get_value())
        m, out = _Motion(), np.full((len(x), 6), np.nan)
        for k in range(len(x)):
            self._fill_motion(*(np.ascontiguousarray(a[k], dtype=float)
                                for a in (x, x_r, xd_r, z)), R_d, m)
            out[k] = m.s
        return out

    def _fill_motion(self, x, x_r, xd_r, z, R_d, m: _Motion) -> None:
        motion_kernel(x, x_r, xd_r, z, R_d, self._gains, self._chain.arrays, m.buf)

    def _calc_e_pr(self, context, output: BasicVector):
        output.SetFromVector(self._motion_entry.Eval(context).e_pr)

    def _calc_s(self, context, output: BasicVector):
        output.SetFromVector(self._motion_entry.Eval(context).s)

    def _calc_errors(self, context, output: BasicVector):
        p = self._ports
        error_vector_kernel(self._motion_entry.Eval(context).buf, p["F_ext"].Eval(context),
                            p["F_r"].Eval(context), p["M_ext"].Eval(context),
                            output.get_mutable_value())

    # -- the torque law ------------------------------------------------------------------------
    def compute_torque(self, context) -> np.ndarray:
        """Eq. (30) at the current inputs, before the limits (may be non-finite)."""
        tau, limited = np.empty(7), np.empty(7)
        self._torque(context, self._zero7, tau, limited, self.nulled_force(context), 0)
        return tau

    def _torque(self, context, tau_previous, tau_raw, tau_out, F_null, nulling) -> int:
        """The compiled torque law and limits (:func:`._kernels.torque_step_kernel`), the
        force admitted with the target model's ``Kf`` input where it has one, and the contact
        nulling's step on ``F_null`` with ``nulling`` 1 (in contact) or 2 (not)."""
        p = self._ports
        Kf = self._zero6 if self._Kf_port is None else self._Kf_port.Eval(context)
        return torque_step_kernel(self._motion_entry.Eval(context).buf,
                                  p["xdd_r"].Eval(context), p["F_ext"].Eval(context),
                                  p["M_ext"].Eval(context), Kf, p["z_dot"].Eval(context),
                                  self._gains, self._chain.arrays, F_null, nulling,
                                  tau_previous, tau_raw, tau_out)

    def nulled_force(self, context) -> np.ndarray:
        """``F_null`` (3, N): the push the law takes back on its uncancelled translational
        axes (:func:`.equations.contact_nulling_step`)."""
        return np.array(context.get_discrete_state(self._null_index).get_value())

    # -- events --------------------------------------------------------------------------------
    def _update(self, context, discrete_state):
        # discrete_state holds the previous torque on entry: the kernel reads it and, on OK,
        # overwrites it with the limited new one; otherwise the previous one holds. F_null
        # takes its step in place after the torque that used it.
        tau = discrete_state.get_mutable_value(self._tau_index)
        nulling = 0
        if self._nulling:
            port = self._contact_port
            nulling = 1 if port.HasValue(context) and port.Eval(context)[0] > 0.5 else 2
        if self._torque(context, tau, self._tau_raw, tau,
                        discrete_state.get_mutable_value(self._null_index), nulling) != OK:
            count = context.get_discrete_state(self._status_index).GetAtIndex(0)
            discrete_state.get_mutable_vector(self._status_index).SetAtIndex(0, count + 1.0)

    def _initialize(self, context, discrete_state):
        x = self._state_port.Eval(context)
        if not np.all(np.isfinite(x)):
            return
        R_WT, tau0 = _initial_pose_and_torque(self._plant, x[:7], self._tau_max)
        if self._config.orientation_reference == "initial":
            discrete_state.get_mutable_vector(self._R_d_index).SetFromVector(R_WT.reshape(-1))
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(tau0)


def AddRobustModelReachingController(builder: DiagramBuilder,
                                     config: ModelReachingConfig | None = None,
                                     plant: MultibodyPlant | None = None, *, q0=None,
                                     rpy_d=None, plant_inertials: str = "G",
                                     plant_friction: bool = False, name: str = "controller",
                                     sensor_error=None, force_axes=None,
                                     Kf_force=None, admitted_in_full=1.0,
                                     ) -> RobustModelReachingController:
    """Adds a :class:`RobustModelReachingController` named ``name`` to ``builder``."""
    return builder.AddNamedSystem(name, RobustModelReachingController(
        config, plant, q0=q0, rpy_d=rpy_d, plant_inertials=plant_inertials,
        plant_friction=plant_friction, sensor_error=sensor_error, force_axes=force_axes,
        Kf_force=Kf_force, admitted_in_full=admitted_in_full))
