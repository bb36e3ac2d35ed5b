"""The RLS environment estimator as a Drake system, (10)-(14) with Remarks 4-5:
:class:`RlsEnvironmentEstimator` and :func:`AddRlsEnvironmentEstimator`. The equations are in
:mod:`mfi_drake.control.estimator.equations`."""

import math

import numpy as np
from pydrake.systems.framework import Context, LeafSystem

from mfi_drake.control.estimator.config import RlsConfig
from mfi_drake.control.estimator.equations import (
    AXIS_STATE,
    GLOBAL_STATE,
    OUTPUT_NAMES,
    estimator_outputs,
    estimator_step,
    initial_state,
    pack_parameters,
)
from mfi_drake.errors import require

__all__ = ["AddRlsEnvironmentEstimator", "RlsEnvironmentEstimator"]


class RlsEnvironmentEstimator(LeafSystem):
    """Per-axis RLS estimate of the Kelvin-Voigt environment (8), (10)-(14), Remarks 4-5.

    .. pydrake_system::

        name: RlsEnvironmentEstimator
        input_ports:
        - tool_position
        - tool_velocity
        - F_ext
        output_ports:
        - Ke_hat
        - De_hat
        - xe_hat
        - in_contact
        - Ke_last
        - De_last
        - push_sign

    Inputs (``num_axes`` each, world frame): ``tool_position`` (m), ``tool_velocity`` (m/s),
    ``F_ext`` (N, the measured force on the tool; ``F_e = -F_ext``). Outputs: ``Ke_hat``
    (N/m), ``De_hat`` (N s/m), ``xe_hat`` (m), ``num_axes`` each, and ``in_contact`` (1, 0.0 or
    1.0); ``Ke_last``, ``De_last`` (the last contact's estimate, kept after a release while
    the world does not contradict it; the prior before the first contact) and ``push_sign``
    (-1, 0 or +1 per axis: the direction in which the environment pushed the tool at the
    latest contact onset), see :func:`~.equations.estimator_outputs`.

    One periodic discrete update at ``config.period`` (offset 0),
    :func:`~.equations.estimator_step`, reads the inputs, runs the contact detector and, in
    contact, one step of (13) per axis. Discrete group 0 holds the estimator's state
    (:data:`~.equations.AXIS_STATE` per axis, then :data:`~.equations.GLOBAL_STATE`); the
    outputs are functions of it, computed in the same update and held as one discrete group
    each (groups 1-7, in port order), so every output is a state output port (no direct
    feedthrough). A context whose state is set from outside must set all groups.
    """

    def __init__(self, config: RlsConfig, num_axes: int = 3):
        super().__init__()
        config.validate("estimator")
        require(isinstance(num_axes, int) and num_axes >= 1, "estimator.num_axes",
                f"must be an integer >= 1 (got {num_axes!r})")
        self._config = config
        self._n = num_axes
        self._params = pack_parameters(config)

        self._position_port = self.DeclareVectorInputPort("tool_position", num_axes)
        self._velocity_port = self.DeclareVectorInputPort("tool_velocity", num_axes)
        self._force_port = self.DeclareVectorInputPort("F_ext", num_axes)

        initial = initial_state(config, num_axes)
        self._state_index = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        initial_outputs = tuple(np.zeros(1 if name == "in_contact" else num_axes)
                                for name in OUTPUT_NAMES)
        estimator_outputs(initial, self._params, initial_outputs)
        for name, value in zip(OUTPUT_NAMES, initial_outputs, strict=True):
            self.DeclareStateOutputPort(name, self.DeclareDiscreteState(value))

        # Scratch of the update, carrying nothing between calls: every update rewrites all
        # groups before they are copied into its result.
        self._scratch = self.AllocateDiscreteVariables()
        groups = [self._scratch.get_mutable_value(i) for i in range(self._scratch.num_groups())]
        self._step_args = (self._params, groups[0], tuple(groups[1:]))  # p, s, out

    def _update(self, context: Context, discrete_state) -> None:
        """One compiled call computes the new state and outputs from the inputs and the state
        (``discrete_state`` holds a copy of it on entry); one copy writes all groups."""
        f = self._force_port.Eval(context)
        x, v = self._position_port.Eval(context), self._velocity_port.Eval(context)
        state = discrete_state.get_mutable_value(self._state_index)  # read only
        if not estimator_step(state, x, v, f, -1.0, *self._step_args):
            estimator_step(state, x, v, f, math.hypot(*f.tolist()), *self._step_args)
        discrete_state.SetFrom(self._scratch)

    # -- accessors for analysis and tests ---------------------------------------------------

    def _axes(self, context: Context, name: str) -> np.ndarray:
        """Field ``name`` of :data:`~.equations.AXIS_STATE` on every axis (a copy)."""
        state = context.get_discrete_state(self._state_index).get_value()
        axes = state[:AXIS_STATE.size * self._n].reshape(self._n, AXIS_STATE.size)
        return np.array(AXIS_STATE.get(axes, name))

    def _global(self, context: Context, name: str) -> float:
        state = context.get_discrete_state(self._state_index).get_value()
        return float(state[AXIS_STATE.size * self._n + GLOBAL_STATE.offset(name)])

    def get_theta(self, context: Context) -> np.ndarray:
        """Raw estimates (num_axes, 3): ``[K_e, D_e, b]`` per axis in SI units (N/m, N s/m,
        N; unclamped)."""
        L = self._config.length_scale
        return self.get_normalised_theta(context) / np.array([L, L, 1.0])

    def get_normalised_theta(self, context: Context) -> np.ndarray:
        """``theta = [K_e L, D_e L, b]`` per axis (num_axes, 3) (N, N s, N): the coordinates
        of ``Gamma``, ``rho_M`` and ``V_theta`` (14)."""
        return self._axes(context, "theta")

    def get_covariances(self, context: Context) -> np.ndarray:
        """``Gamma`` per axis (num_axes, 3, 3), in the coordinates of
        :meth:`get_normalised_theta` (last row and column 0 with ``Gamma0_offset = 0``)."""
        return self._axes(context, "Gamma")

    def get_latched_position(self, context: Context) -> np.ndarray:
        """``x_latch`` per axis (m): the tool position at the latest contact onset."""
        return self._axes(context, "x_latch")

    def get_nan_event_count(self, context: Context) -> int:
        """Samples skipped because an input was NaN or infinite."""
        return int(self._global(context, "nan_events"))

    def get_freeze_counts(self, context: Context) -> np.ndarray:
        """Per axis, RLS steps with the covariance frozen (``lambda_max(Gamma) >= rho_M``)."""
        return self._axes(context, "freeze_steps").astype(int)

    def get_contact_onset_count(self, context: Context) -> int:
        """Number of times contact was made (latches)."""
        return int(self._global(context, "onsets"))

    def get_rls_step_count(self, context: Context) -> int:
        """Number of samples on which the RLS ran."""
        return int(self._global(context, "rls_steps"))

    def is_in_contact(self, context: Context) -> bool:
        """The contact flag in the state."""
        return self._global(context, "in_contact") > 0.5

    def run_metrics(self, context: Context) -> dict:
        """Counters for run.json: rejected samples, covariance freezes, contacts, RLS steps."""
        return {"nan_events": self.get_nan_event_count(context),
                "covariance_freeze_steps": self.get_freeze_counts(context).tolist(),
                "contact_onsets": self.get_contact_onset_count(context),
                "rls_steps": self.get_rls_step_count(context)}


def AddRlsEnvironmentEstimator(builder, config: RlsConfig, name: str = "estimator",
                               num_axes: int = 3) -> RlsEnvironmentEstimator:
    """Adds a named :class:`RlsEnvironmentEstimator` to ``builder`` (a ``DiagramBuilder``)."""
    return builder.AddNamedSystem(name, RlsEnvironmentEstimator(config, num_axes))
