"""A delay of the actuation by whole plant steps: the latency of an LCM round trip in simulation.

The wired station has none (a controller's update at ``t_k`` reads the state ``x_(k+1)`` the
plant has just stepped to: :mod:`mfi_drake.station.station`). On the real robot the command the
controller computes from status k reaches the joints one period or more later (the LCM hop to
the driver and libfranka's next 1 kHz tick). ``station.plant.actuation_delay_steps = N`` puts
``N`` steps between the controller's torque and the plant (:class:`ActuationDelay`): 1 is the
lock-step LCM path's latency (tests/hardware/test_hardware.py), so a controller's gains can be
checked against the latency before it runs over LCM.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem


class ActuationDelay(LeafSystem):
    """Output = the input of ``num_steps`` periods ago (a shift register in discrete state).

    .. pydrake_system::

        name: ActuationDelay
        input_ports:
        - u
        output_ports:
        - y

    Discrete state: the ``num_steps`` last inputs, oldest first (``num_steps * size``); the
    output is the oldest (a state output: no direct feedthrough). At initialization every slot
    is filled with the input then: the controller's torque *before* its own initialization
    event (Drake runs them simultaneously), so its default must be a sensible torque (the
    model-reaching law's is its gravity hold at ``q0``); then the delay adds no start-up
    transient. A periodic update at ``period`` shifts the register.
    """

    def __init__(self, size: int, num_steps: int, period: float):
        super().__init__()
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1 (got {num_steps})")
        self._size, self._num_steps = size, num_steps
        self._input = self.DeclareVectorInputPort("u", size)
        self._buffer = self.DeclareDiscreteState(size * num_steps)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._shift)
        self.DeclareInitializationDiscreteUpdateEvent(self._fill)
        self.DeclareVectorOutputPort(
            "y", size, self._output,
            prerequisites_of_calc={self.discrete_state_ticket(self._buffer)})

    def _fill(self, context, discrete_state) -> None:
        u = self._input.Eval(context)
        discrete_state.get_mutable_vector(self._buffer).SetFromVector(
            np.tile(u, self._num_steps))

    def _shift(self, context, discrete_state) -> None:
        buffer = context.get_discrete_state(self._buffer).get_value()
        shifted = np.concatenate([buffer[self._size:], self._input.Eval(context)])
        discrete_state.get_mutable_vector(self._buffer).SetFromVector(shifted)

    def _output(self, context, output: BasicVector) -> None:
        output.SetFromVector(context.get_discrete_state(self._buffer).get_value()[:self._size])
