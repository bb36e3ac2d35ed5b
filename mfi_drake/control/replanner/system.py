"""The replanner's LeafSystem: the program of (15)-(16) built once, its coefficients written
every T_sr by :func:`~mfi_drake.control.replanner.equations.program_coefficients`, solved by
OSQP through ``MathematicalProgram``. Design and measurements: ``docs/design/replanner.md``."""

import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.solvers import (
    MathematicalProgram,
    MathematicalProgramResult,
    OsqpSolver,
    SolverOptions,
)
from pydrake.systems.framework import BasicVector, LeafSystem

from mfi_drake.control.replanner.config import (
    ANCHOR_VELOCITY_CHOICES,
    LENGTH_SCALE,
    ReplannerConfig,
)
from mfi_drake.control.replanner.equations import (
    BOUNDS,
    PROBLEM,
    HeldPlan,
    Horizon,
    anchor_velocity,
    empty_coefficients,
    evaluate_plan,
    held_plan,
    horizon_matrices,
    pack_problem,
    position_weights,
    program_coefficients,
    unilateral_push_sign,
    warm_start,
)
from mfi_drake.control.target_model import force_admission
from mfi_drake.control.trajectories import DesiredTrajectory
from mfi_drake.errors import ConfigError, check_vector

_K_E, _D_E, _Q, _V0 = (PROBLEM.slice(name) for name in ("K_e", "D_e", "Q", "v0"))


class SolveTimeStats:
    """Wall and OSQP times (s) and iterations of every solve: diagnostics on the system, not
    in the Context (no output or update reads them)."""

    _FIELDS = ("wall", "cpu", "osqp_setup", "osqp_solve", "osqp_polish", "osqp_run",
               "iterations")

    def __init__(self):
        self.clear()

    def record(self, wall: float, details, cpu: float = float("nan")) -> None:
        """One solve: wall and thread CPU time around update and Solve, OSQP's ``details``."""
        for name, value in zip(self._FIELDS, (wall, cpu, details.setup_time, details.solve_time,
                                              details.polish_time, details.run_time,
                                              details.iter), strict=True):
            getattr(self, name).append(value)

    def clear(self) -> None:
        for name in self._FIELDS:
            setattr(self, name, [])

    def summary(self) -> dict:
        """Median / p99 / count of each field (None when nothing was recorded)."""
        def stats(values):
            if not values:
                return {"median": None, "p99": None, "count": 0}
            return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)),
                    "count": len(values)}
        return {(name if name == "iterations" else f"{name}_s"): stats(getattr(self, name))
                for name in self._FIELDS}


class ReplanProgram:
    """The program of (15)-(16) for the three axes over ``Y`` (6N, axis after axis), built
    once: per axis a quadratic cost, one linear cost, the velocity box, the constant rows
    (kinematics, acceleration bounds) and the force rows (16).

    A solver resource, not simulation state: its memo (the ``K^_e``, ``D^_e``, ``Q`` its
    Hessians and force rows were written with, and their ``scale``) describes what the
    program holds, so an update from any Context rewrites what differs from its problem.
    """

    def __init__(self, config: ReplannerConfig, horizon: Horizon):
        n, h = horizon.t_knot.shape[0], horizon.period
        self._horizon, self._n = horizon, n
        self._bounds = BOUNDS.pack(
            xd_min=config.xd_min, xd_max=config.xd_max, xdd_min=config.xdd_min,
            xdd_max=config.xdd_max, F_min=config.F_min, F_max=config.F_max,
            reach=config.unilateral_reach)
        self.coefficients = empty_coefficients(n)  # scratch, and the memo's scale
        self._written_KD = None  # K^_e, D^_e whose force rows are in the program
        self._written_KDQ = None  # K^_e, D^_e, Q whose Hessians are in the program
        prog = MathematicalProgram()
        Y = prog.NewContinuousVariables(6 * n, "Y")
        velocities = np.concatenate([np.arange(2 * n * i + n, 2 * n * (i + 1)) for i in range(3)])
        self._box = prog.AddBoundingBoxConstraint(-np.ones(3 * n), np.ones(3 * n),
                                                  Y[velocities]).evaluator()
        self._linear_cost = prog.AddLinearCost(np.zeros(6 * n), 0.0, Y).evaluator()
        self._costs = [prog.AddQuadraticCost(np.eye(2 * n), np.zeros(2 * n),
                                             Y[2 * n * i:2 * n * (i + 1)],
                                             is_convex=True).evaluator() for i in range(3)]
        xdd = np.array([config.xdd_min, config.xdd_max], dtype=float)
        prog.AddLinearConstraint(*_constant_rows(horizon, h * h * xdd / LENGTH_SCALE), Y)
        # Column-major, as Eigen stores a matrix: nanobind (drake >= 1.58) copies a row-major
        # array element by element (docs/design/drake_versions.md).
        self._A_F = np.zeros((3 * n, 6 * n), order="F")
        self._rows = np.arange(3 * n)
        self._x_cols = np.concatenate([2 * n * i + np.arange(n) for i in range(3)])
        self._A_F[self._rows, self._x_cols] = 1.0
        self._A_F[self._rows, self._x_cols + n] = 1.0
        self.force_rows = prog.AddLinearConstraint(self._A_F, -np.ones(3 * n), np.ones(3 * n),
                                                   Y).evaluator()
        self._zeros = np.zeros(2 * n)
        self._no_lower, self._no_upper = np.full(3 * n, -np.inf), np.full(3 * n, np.inf)
        self._relax = bool(config.relax_force_bounds)
        self._prog, self._solver = prog, OsqpSolver()
        self._result = MathematicalProgramResult()  # reused by every Solve
        self._options = _osqp_options(config)

    def update(self, problem: np.ndarray, x_d: np.ndarray, F_d: np.ndarray) -> None:
        """Writes the coefficients of ``problem`` (:data:`PROBLEM`) and the desired samples
        ``x_d``, ``F_d`` (NQ, 3); a Hessian or the force rows only when their inputs changed."""
        n, c = self._n, self.coefficients
        KD = problem[_K_E].tolist() + problem[_D_E].tolist()
        KDQ = KD + problem[_Q].tolist()
        new_cost = KDQ != self._written_KDQ
        program_coefficients(self._horizon, problem, self._bounds, x_d, F_d, new_cost, c)
        self._box.set_bounds(c.box_lb, c.box_ub)
        self._linear_cost.UpdateCoefficients(c.g, 0.0)
        if new_cost:
            old = self._written_KDQ
            for i in range(3):
                if old is None or KDQ[i] != old[i] or KDQ[3 + i] != old[3 + i] \
                        or KDQ[6 + i] != old[6 + i]:
                    self._costs[i].UpdateCoefficients(np.asfortranarray(c.hessians[i]),
                                                      self._zeros, 0.0, is_convex=True)
            self._written_KDQ = KDQ
        if KD != self._written_KD:
            self._A_F[self._rows, self._x_cols] = np.repeat(c.force_k, n)
            self._A_F[self._rows, self._x_cols + n] = np.repeat(c.force_d, n)
            self.force_rows.UpdateCoefficients(self._A_F, c.lb_F, c.ub_F)
            self._written_KD = KD
        else:
            self.force_rows.set_bounds(c.lb_F, c.ub_F)

    def solve(self, guess) -> tuple[MathematicalProgramResult, bool]:
        """``(result, relaxed)`` from the initial guess ``guess`` (6N, or None); a failed solve
        is retried without the force bounds if configured (the next update restores them)."""
        result = self._result
        self._solver.Solve(self._prog, guess, self._options, result)
        relaxed = not result.is_success() and self._relax
        if relaxed:
            self.force_rows.set_bounds(self._no_lower, self._no_upper)
            self._solver.Solve(self._prog, guess, self._options, result)
        return result, relaxed


def _constant_rows(horizon: Horizon, acceleration_bounds: np.ndarray):
    """``(A, lb, ub)`` of the constant rows in ``Y``: per axis the kinematics (= 0) and
    ``h (dv_k+1 - dv_k) = h^2 a_k`` (mm) within ``acceleration_bounds`` (2, 3, mm)."""
    n, h, col = horizon.t_knot.shape[0], horizon.period, horizon.col
    A = np.zeros((6 * n, 6 * n))
    lb, ub = np.zeros(6 * n), np.zeros(6 * n)
    for i in range(3):
        block = slice(2 * n * i, 2 * n * (i + 1))
        A[2 * n * i:2 * n * i + n, block] = horizon.Dyn * col / LENGTH_SCALE
        A[2 * n * i + n:2 * n * (i + 1), block] = h * horizon.Acc * col / LENGTH_SCALE
        lb[2 * n * i + n:2 * n * (i + 1)] = acceleration_bounds[0, i]
        ub[2 * n * i + n:2 * n * (i + 1)] = acceleration_bounds[1, i]
    return A, lb, ub


def _osqp_options(config: ReplannerConfig) -> SolverOptions:
    options, sid = SolverOptions(), OsqpSolver.id()
    for name, value in (("eps_abs", float(config.eps_abs)), ("eps_rel", float(config.eps_rel)),
                        ("max_iter", int(config.max_iter)),
                        ("polishing", int(bool(config.polish))),
                        ("check_termination", int(config.check_termination)),
                        ("adaptive_rho_interval", int(config.adaptive_rho_interval)),
                        ("scaling", int(config.scaling)), ("rho", float(config.rho)),
                        ("verbose", 0)):
        options.SetOption(sid, name, value)
    return options


def _axes_mask(axes, default, field: str) -> np.ndarray:
    """Three booleans (x, y, z) from ``axes`` (None: ``default``)."""
    if axes is None:
        return np.array(default, dtype=bool)
    mask = np.asarray(axes, dtype=bool)
    if mask.shape != (3,):
        raise ConfigError(field, f"must have 3 entries (got shape {mask.shape})")
    return mask


class TrajectoryReplanner(LeafSystem):
    """MPC replanner of (15)-(16): holds a plan, re-solved every ``period``.

    .. pydrake_system::

        name: TrajectoryReplanner
        input_ports:
        - tool_position
        - tool_velocity
        - Ke_hat
        - De_hat
        - xe_hat
        - push_sign (optional)
        - Kd (optional)
        - Kf (optional)
        - in_contact (optional)
        output_ports:
        - reference

    Inputs (3 each, world): the measured tool position (m) and velocity (m/s); the RLS
    estimate ``Ke_hat`` (N/m), ``De_hat`` (N s/m), ``xe_hat`` (m); the estimator's
    ``push_sign``; the target model's ``Kd`` diagonal (6, N/m) and ``Kf`` (6); the
    estimator's ``in_contact`` (1). Output ``reference`` (12): ``[x_r; x_r'; x_r''; F_r]``
    (m, m/s, m/s^2, N on the tool) of the held plan at the context time (no direct
    feedthrough).

    State: abstract state 0 the :class:`HeldPlan`; discrete state 0 ``[fallback_count,
    solve_count, relaxed_count]``, 1 the active pure force axes, 2 the held motion axes and
    their tip offsets ``x(t0) - x_d(t0)`` (6). A periodic unrestricted update (offset 0), an
    initialization and a forced event replan with one :class:`ReplanProgram`, warm-started
    with the held plan shifted.

    ``force_axes`` (3 bools, None = all): the axes that plan against the estimate (16) with
    ``environment_axes = "force_axes"``. ``pure_force_axes`` (3 bools, None = none): the axes
    given ``x_r = x_d``, ``F_r = F_d`` once the ``Kd`` input there is 0, with
    ``force_reference = "desired_on_pure_force_axes"``. ``held_axes`` (3 bools, None = none)
    with ``Kf_force`` (6): the motion axes given the desired motion from the tip (``x_r =
    x(t0) + x_d - x_d(t0)``) in contact (``in_contact``) once the ``Kf`` input has begun the
    switch (``w > 0``, :func:`force_admission`), with ``motion_in_contact = "from_tip"``. A
    failed solve is retried without the force bounds, then keeps the held plan while it
    covers the next period, else the desired trajectory. Reasons:
    ``docs/design/replanner.md``.
    """

    def __init__(self, config: ReplannerConfig, trajectory: DesiredTrajectory,
                 path: str = "replanner", force_axes=None, pure_force_axes=None,
                 held_axes=None, Kf_force=None):
        super().__init__()
        config.validate(path)
        if not isinstance(trajectory, DesiredTrajectory):
            raise ConfigError("trajectory", "must be a DesiredTrajectory")
        self._config, self._trajectory = config, trajectory
        conform = config.environment_axes == "force_axes"
        self._environment_mask = _axes_mask(force_axes if conform else None, [True] * 3,
                                            f"{path}.force_axes").astype(float)
        desired = config.force_reference == "desired_on_pure_force_axes"
        self._desired_mask = _axes_mask(pure_force_axes if desired else None, [False] * 3,
                                        f"{path}.pure_force_axes")
        from_tip = config.motion_in_contact == "from_tip" and Kf_force is not None
        self._held_mask = _axes_mask(held_axes if from_tip else None, [False] * 3,
                                     f"{path}.held_axes")
        self._Kf_force = (np.zeros(6) if Kf_force is None
                          else check_vector(Kf_force, f"{path}.Kf_force", 6))
        self._n, self._period = config.num_intervals, float(config.period)
        self._horizon = horizon_matrices(self._period, self._n)
        self._program = ReplanProgram(config, self._horizon)
        self._Q = np.asarray(config.Q, dtype=float)
        self._R = np.asarray(config.R, dtype=float)
        self._anchor_mode = ANCHOR_VELOCITY_CHOICES.index(config.anchor_velocity)
        self.stats = SolveTimeStats()
        # Scratch buffers, overwritten by every call and carrying nothing between calls.
        self._x_d, self._F_d = np.zeros((3 * self._n, 3)), np.zeros((3 * self._n, 3))
        self._guess = np.zeros(6 * self._n)
        self._sample, self._desired_sample = np.zeros((4, 3)), np.zeros((4, 3))
        self._zeros = np.zeros(3)
        self._declare_ports_and_state()

    def _declare_ports_and_state(self) -> None:
        self._position_port = self.DeclareVectorInputPort("tool_position", 3)
        self._velocity_port = self.DeclareVectorInputPort("tool_velocity", 3)
        self._Ke_port = self.DeclareVectorInputPort("Ke_hat", 3)
        self._De_port = self.DeclareVectorInputPort("De_hat", 3)
        self._xe_port = self.DeclareVectorInputPort("xe_hat", 3)
        self._push_port = self.DeclareVectorInputPort("push_sign", 3)  # optional
        self._Kd_port = self.DeclareVectorInputPort("Kd", 6)  # optional
        self._Kf_port = self.DeclareVectorInputPort("Kf", 6)  # optional
        self._contact_port = self.DeclareVectorInputPort("in_contact", 1)  # optional
        self._plan_index = self.DeclareAbstractState(AbstractValue.Make(HeldPlan("desired")))
        self._counts_index = self.DeclareDiscreteState(3)
        self._active_index = self.DeclareDiscreteState(3)  # 1: pure force axis given x_d, F_d
        self._held_index = self.DeclareDiscreteState(6)  # held axes (1/0), tip offsets (m)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._replan)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._replan)
        self.DeclareForcedUnrestrictedUpdateEvent(self._replan)  # for one-step tests
        depends = {self.time_ticket(), self.abstract_state_ticket(self._plan_index),
                   self.discrete_state_ticket(self._active_index),
                   self.discrete_state_ticket(self._held_index)}
        # One output for the one computation; the wiring splits it with a Demultiplexer.
        self.DeclareVectorOutputPort("reference", 12, self._calc_reference,
                                     prerequisites_of_calc=depends)

    # --- one replan ---------------------------------------------------------------------------

    def solve(self, t0: float, x0, v0, Ke, De, xe, initial_guess=None, push_sign=None,
              Q=None):
        """``(success, v)``: the knot velocities v_1..v_N (N, 3; None on failure) solved at
        ``t0`` (3-vectors as the input ports; ``Q`` None: the configured weights;
        ``initial_guess``: (N, 3) knot velocities). Records ``self.stats``; no Context."""
        problem = self._problem(x0, v0, Ke, De, xe, push_sign, Q)
        guess = None
        if initial_guess is not None:  # read-only, as a held plan's (one compiled variant)
            velocities = np.array(initial_guess, dtype=float)
            velocities.flags.writeable = False
            guess = (velocities, 0)
        return self._solve(t0, problem, guess)[:2]

    def plan(self, t0: float, x0, v0, v, Ke, De, xe, push_sign=None) -> HeldPlan:
        """The :class:`HeldPlan` of knot velocities ``v`` (N, 3) solved by :meth:`solve`."""
        return held_plan(t0, self._period, self._problem(x0, v0, Ke, De, xe, push_sign, None),
                         np.ascontiguousarray(v, dtype=float))

    def _problem(self, x0, v0, Ke, De, xe, push_sign, Q) -> np.ndarray:
        vectors = (x0, v0, Ke, De, xe, self._zeros if push_sign is None else push_sign,
                   self._Q if Q is None else Q)
        problem = np.empty(PROBLEM.size)
        pack_problem(*[np.asarray(value, dtype=float) for value in vectors], self._R, problem)
        return problem

    def _solve(self, t0, problem, guess):
        """:meth:`solve` of a packed ``problem``, ``guess`` = None or ``(velocities, first)``
        (:func:`warm_start`), and whether it was relaxed."""
        start, start_cpu = time.perf_counter(), time.thread_time()
        self._trajectory.samples_into(t0 + self._horizon.t_quad, self._x_d, self._F_d)
        self._program.update(problem, self._x_d, self._F_d)
        Y0 = None
        if guess is not None:
            Y0 = self._guess
            horizon = self._horizon
            warm_start(horizon.Mx_knot, horizon.col, guess[0], guess[1], problem[_V0], Y0)
        result, relaxed = self._program.solve(Y0)
        wall, cpu = time.perf_counter() - start, time.thread_time() - start_cpu
        self.stats.record(wall, result.get_solver_details(), cpu)
        if not result.is_success():
            return False, None, relaxed
        n = self._n
        Y = result.get_x_val().reshape(3, 2, n)  # [dx_x, dv_x, dx_y, dv_y, dx_z, dv_z]
        # C order, as every other (N, 3) array: one compiled variant of integrate_plan
        v = problem[_V0] + np.ascontiguousarray(Y[:, 1, :].T) * self._horizon.col[n]
        return True, v, relaxed

    # --- events and outputs -------------------------------------------------------------------

    def _replan(self, context, state) -> None:
        t0 = context.get_time()
        previous = context.get_abstract_state(self._plan_index).get_value()
        Ke, De, Kd, active = self._environment(context)
        v0, push, Q = self._event_inputs(context, previous, Ke, Kd, active)
        problem = self._problem(self._position_port.Eval(context), v0, Ke, De,
                                self._xe_port.Eval(context), push, Q)
        state.get_mutable_discrete_state(self._active_index).SetFromVector(
            active.astype(float))
        state.get_mutable_discrete_state(self._held_index).SetFromVector(
            self._held_motion(context, t0))
        guess = None
        if previous.kind == "qp":  # the held plan, shifted by the elapsed intervals
            guess = (previous.v, max(int(round((t0 - previous.t0) / self._period)), 0) + 1)
        ok, v, relaxed = self._solve(t0, problem, guess)
        counts = context.get_discrete_state(self._counts_index).get_value().copy()
        if ok:
            plan = held_plan(t0, self._period, problem, v)
            counts[1] += 1
            counts[2] += relaxed
        else:
            counts[0] += 1
            keep = previous.kind == "qp" and previous.t_end >= t0 + self._period - 1e-12
            plan = previous if keep else HeldPlan("desired")
        state.get_mutable_abstract_state(self._plan_index).set_value(plan)
        state.get_mutable_discrete_state(self._counts_index).SetFromVector(counts)

    def _held_motion(self, context, t0: float) -> np.ndarray:
        """``[held (3, 1/0); x(t0) - x_d(t0) (3)]``: the held motion axes in contact once the
        ``Kf`` input has begun the switch, and where the tip is against the desired motion.
        Out of contact the tip is free and the axes are planned (their position feedback)."""
        out = np.zeros(6)
        if not self._held_mask.any() or not self._Kf_port.HasValue(context) or not (
                self._contact_port.HasValue(context)
                and self._contact_port.Eval(context)[0] > 0.5):
            return out
        w = force_admission(np.asarray(self._Kf_port.Eval(context), dtype=float),
                            self._Kf_force)
        if np.max(w) <= 0.0:
            return out
        desired = self._desired_sample
        self._trajectory.sample_into(t0, desired)
        out[:3] = self._held_mask
        out[3:] = np.where(self._held_mask,
                           np.asarray(self._position_port.Eval(context)) - desired[0], 0.0)
        return out

    def _environment(self, context):
        """``(K^_e, D^_e, Kd, active)``: the estimate where the plan conforms to it, the ``Kd``
        input (None if unconnected), the pure force axes active from now on (``K_d`` is 0)."""
        mask = self._environment_mask
        Ke, De = mask * self._Ke_port.Eval(context), mask * self._De_port.Eval(context)
        Kd = self._Kd_port.Eval(context) if self._Kd_port.HasValue(context) else None
        active = self._desired_mask.copy()
        if Kd is not None:
            active &= np.asarray(Kd, dtype=float)[:3] <= 0.0
        if active.any():
            planned = np.where(active, 0.0, 1.0)
            Ke, De = planned * Ke, planned * De
        return Ke, De, Kd, active

    def _event_inputs(self, context, previous, Ke, Kd, active):
        """``(v0, push, Q)``: :func:`anchor_velocity`, :func:`unilateral_push_sign` (None if
        ``unilateral`` is off), :func:`position_weights` (None without ``Kd``; the configured
        ``Q`` on the active pure force axes, whose ``x_r`` is not used)."""
        t0, config = context.get_time(), self._config
        previous_active = context.get_discrete_state(self._active_index).get_value() > 0.5
        v0 = np.empty(3)
        anchor_velocity(self._evaluate_plan(previous, t0, previous_active)[1],
                        self._velocity_port.Eval(context), self._anchor_mode,
                        float(config.anchor_velocity_mismatch), v0)
        push = None
        if config.unilateral:
            push = np.empty(3)
            estimated = (self._push_port.Eval(context) if self._push_port.HasValue(context)
                         else self._zeros)
            unilateral_push_sign(estimated, self._trajectory.force(t0), Ke, push)
        Q = None
        if Kd is not None:
            Q = np.empty(3)
            position_weights(self._Q, np.asarray(Kd, dtype=float), float(config.Q_stiffness),
                             Q)
            if active.any():
                Q = np.where(active, self._Q, Q)
        return v0, push, Q

    def _evaluate_plan(self, plan: HeldPlan, t: float, active=None) -> np.ndarray:
        """``[x_r; x_r'; x_r''; F_r]`` (4, 3) of ``plan`` at ``t`` in a scratch buffer (valid
        until the next call); the desired samples on the ``active`` axes (3 bools or None)."""
        out = self._sample
        if plan.kind == "qp":
            evaluate_plan(t, plan.t0, plan.h, plan.x, plan.v, plan.a, plan.problem, out)
            if active is not None and active.any():
                desired = self._desired_sample
                self._trajectory.sample_into(t, desired)
                out[:, active] = desired[:, active]
        else:
            self._trajectory.sample_into(t, out)
        return out

    def _calc_reference(self, context, output: BasicVector) -> None:
        plan = context.get_abstract_state(self._plan_index).get_value()
        active = context.get_discrete_state(self._active_index).get_value() > 0.5
        t = context.get_time()
        out = self._evaluate_plan(plan, t, active)
        held = (context.get_discrete_state(self._held_index).get_value()
                if self._held_mask.any() else self._zeros)
        if held[0] > 0.5 or held[1] > 0.5 or held[2] > 0.5:
            desired = self._desired_sample
            self._trajectory.sample_into(t, desired)
            for i in range(3):
                if held[i] > 0.5:
                    out[:, i] = desired[:, i]
                    out[0, i] += held[3 + i]
        output.SetFromVector(out.ravel())

    # --- accessors ----------------------------------------------------------------------------

    def get_plan(self, context) -> HeldPlan:
        """The plan held in ``context`` (this system's context)."""
        return context.get_abstract_state(self._plan_index).get_value()

    def get_fallback_count(self, context) -> int:
        """Number of replans that took the fallback path."""
        return int(context.get_discrete_state(self._counts_index).get_value()[0])

    def get_solve_count(self, context) -> int:
        """Number of successful replans (the relaxed ones included)."""
        return int(context.get_discrete_state(self._counts_index).get_value()[1])

    def get_relaxed_count(self, context) -> int:
        """Number of successful replans solved without the force bounds."""
        return int(context.get_discrete_state(self._counts_index).get_value()[2])

    def run_metrics(self, context) -> dict:
        """Counters and solve times for run.json (``metrics.run_metrics`` looks for this)."""
        return {"solve_count": self.get_solve_count(context),
                "fallback_count": self.get_fallback_count(context),
                "relaxed_count": self.get_relaxed_count(context),
                "solve_time": self.solve_time_stats()}

    def solve_time_stats(self) -> dict:
        """Median / p99 / count of wall and OSQP times (s) of every solve so far (run.json)."""
        return self.stats.summary()

    @property
    def horizon(self) -> Horizon:
        return self._horizon

    @property
    def program(self) -> ReplanProgram:
        return self._program

    @property
    def config(self) -> ReplannerConfig:
        return self._config

    @property
    def desired_reference_axes(self) -> np.ndarray:
        """True on the axes (x, y, z) given C2's reference x_r = x_d, F_r = F_d."""
        return self._desired_mask.copy()

    @property
    def conforming_axes(self) -> np.ndarray:
        """1 on the axes (x, y, z) whose plan conforms to the estimated environment (16), 0
        on those planned as in free space."""
        return self._environment_mask.copy()
