"""A delay of the actuation by whole plant steps (``station.plant.actuation_delay_steps``):
the latency of the real robot's command path in simulation (docs/design/station.md).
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

    Discrete state: the ``num_steps`` last inputs, oldest first; the output is the oldest (no
    direct feedthrough). Initialization fills every slot with the input then; a periodic
    update at ``period`` shifts the register.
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
