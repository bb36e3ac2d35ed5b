"""Per-call cost of the compiled serial-chain kernels against the MultibodyPlant calls they replace.

Run: ``python analysis/bench_chain_dynamics.py [--calls N] [--inertials RL]``. Every call gets a
different state (a ring of precomputed random states within the joint limits), so no Drake
cache is reused. Times are the median CPU time of the calling thread (``time.thread_time_ns``)
per call, over batches of 20 calls: other processes on the shared machine inflate it less than
wall time, but figures still vary by 10-30 % from run to run.

Drake rows: ``SetPositionsAndVelocities`` alone, then each query *after* setting the state (its
own cost = the row minus the set), and the controller's per-step set of pybind calls
(model_reaching: set state, tool pose, J, bias acceleration, inverse dynamics + gravity, bias
term). Kernel rows called from Python include numba's dispatch (typing and unboxing each
argument, ~0.15 us per array; the chain goes in as one structured record), shown by a no-op
kernel with the same arguments and by the same kernels called from a compiled loop (as the
controller's own kernels call them: no dispatch), with a probe of the one ``np.empty`` that
``inverse_dynamics`` makes inside the kernel.
"""

from __future__ import annotations

import argparse
import time

import numba
import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable, MultibodyForces

from mfi_drake.robot import panda
from mfi_drake.robot.chain_dynamics import SerialChain, inverse_dynamics, kinematics
from mfi_drake.tools.bench.timer import median_us_per_call

NUM_STATES = 64


@numba.njit(cache=False)
def _noop(q, v, vd, with_gravity, chain, tau):
    tau[0] = q[0]


@numba.njit(cache=False)
def _loop_kinematics(qs, vs, chain, R_WT, p_WT, J, Jdot, V, calls):
    for k in range(calls):
        i = k % qs.shape[0]
        kinematics(qs[i], vs[i], chain, R_WT, p_WT, J, Jdot, V)


@numba.njit(cache=False)
def _loop_inverse_dynamics(qs, vs, vds, with_gravity, chain, tau, calls):
    for k in range(calls):
        i = k % qs.shape[0]
        inverse_dynamics(qs[i], vs[i], vds[i], with_gravity, chain, tau)


@numba.njit(cache=False)
def _loop_alloc(n, calls):
    total = 0.0
    for k in range(calls):
        work = np.empty((n, 15))
        work[0, 0] = k
        total += work[0, 0]
    return total


def _in_loop_ns(function, calls: int, repeats: int = 15) -> float:
    """Per-call thread CPU (ns) of ``function(calls)`` (a compiled loop): best of ``repeats``
    (the minimum is the least disturbed by the other processes on the cores)."""
    function(10)
    best = float("inf")
    for _ in range(repeats):
        start = time.thread_time_ns()
        function(calls)
        best = min(best, (time.thread_time_ns() - start) / calls)
    return best


@numba.njit(cache=False)
def _alloc(q, v, vd, with_gravity, chain, tau):
    work = np.empty((q.shape[0], 15))
    work[0, 0] = q[0]
    tau[0] = work[0, 0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000)
    parser.add_argument("--inertials", default="RL", choices=panda.INERTIAL_SETS)
    args = parser.parse_args()
    calls = args.calls

    plant = panda.MakeControllerPlant(args.inertials)
    chain = SerialChain.from_plant(plant)
    arrays = chain.arrays
    n = chain.n
    rng = np.random.default_rng(0)
    qs = rng.uniform(panda.Q_MIN, panda.Q_MAX, (NUM_STATES, n))
    vs = rng.uniform(-1.0, 1.0, (NUM_STATES, n))
    vds = rng.uniform(-3.0, 3.0, (NUM_STATES, n))
    xs = np.concatenate([qs, vs], axis=1)
    R_WT, p_WT = np.empty((3, 3)), np.empty(3)
    J, Jdot, V = np.empty((6, n)), np.empty((6, n)), np.empty(6)
    tau, tau_g = np.empty(n), np.empty(n)

    def state(k):
        return k % NUM_STATES

    # compile / load from cache outside the timing
    start = time.perf_counter()
    kinematics(qs[0], vs[0], arrays, R_WT, p_WT, J, Jdot, V)
    inverse_dynamics(qs[0], vs[0], vds[0], True, arrays, tau)
    _noop(qs[0], vs[0], vds[0], True, arrays, tau)
    _alloc(qs[0], vs[0], vds[0], True, arrays, tau)
    first_calls = time.perf_counter() - start

    def controller_terms(k):
        i = state(k)
        kinematics(qs[i], vs[i], arrays, R_WT, p_WT, J, Jdot, V)
        inverse_dynamics(qs[i], vs[i], vds[i], True, arrays, tau)
        inverse_dynamics(qs[i], vs[i], vds[i], False, arrays, tau_g)

    kernels = {
        "kinematics (pose, J, Jdot, V)": lambda k: kinematics(
            qs[state(k)], vs[state(k)], arrays, R_WT, p_WT, J, Jdot, V),
        "inverse_dynamics, with gravity": lambda k: inverse_dynamics(
            qs[state(k)], vs[state(k)], vds[state(k)], True, arrays, tau),
        "inverse_dynamics, no gravity": lambda k: inverse_dynamics(
            qs[state(k)], vs[state(k)], vds[state(k)], False, arrays, tau),
        "kinematics + 2 inverse_dynamics": controller_terms,
        "probe: no-op kernel, same 6 args": lambda k: _noop(
            qs[state(k)], vs[state(k)], vds[state(k)], True, arrays, tau),
        "probe: that + one np.empty((7, 15))": lambda k: _alloc(
            qs[state(k)], vs[state(k)], vds[state(k)], True, arrays, tau),
    }

    context = plant.CreateDefaultContext()
    frame_T = plant.GetFrameByName(panda.TOOL_TIP_FRAME)
    frame_W = plant.world_frame()
    forces = MultibodyForces(plant)
    kV = JacobianWrtVariable.kV
    origin = np.zeros(3)

    def drake_set(k):
        plant.SetPositionsAndVelocities(context, xs[state(k)])

    def drake_controller(k):
        drake_set(k)
        frame_T.CalcPoseInWorld(context)
        plant.CalcJacobianSpatialVelocity(context, kV, frame_T, origin, frame_W, frame_W)
        plant.CalcBiasSpatialAcceleration(context, kV, frame_T, origin, frame_W, frame_W)
        plant.CalcInverseDynamics(context, vds[state(k)], forces)
        plant.CalcGravityGeneralizedForces(context)
        plant.CalcBiasTerm(context)

    drake = {
        "SetPositionsAndVelocities": drake_set,
        "+ frame CalcPoseInWorld": lambda k: (drake_set(k), frame_T.CalcPoseInWorld(context)),
        "+ CalcJacobianSpatialVelocity": lambda k: (drake_set(k), plant.CalcJacobianSpatialVelocity(
            context, kV, frame_T, origin, frame_W, frame_W)),
        "+ CalcBiasSpatialAcceleration": lambda k: (drake_set(k), plant.CalcBiasSpatialAcceleration(
            context, kV, frame_T, origin, frame_W, frame_W)),
        "+ CalcInverseDynamics": lambda k: (drake_set(k), plant.CalcInverseDynamics(
            context, vds[state(k)], forces)),
        "+ CalcGravityGeneralizedForces": lambda k: (
            drake_set(k), plant.CalcGravityGeneralizedForces(context)),
        "+ CalcBiasTerm": lambda k: (drake_set(k), plant.CalcBiasTerm(context)),
        "+ CalcMassMatrix": lambda k: (drake_set(k), plant.CalcMassMatrix(context)),
        "controller's set (state, X, J, bias, ID, g, Cv)": drake_controller,
    }

    print(f"{args.inertials} model, n = {n}, {calls} calls per row, median thread CPU us per call")
    print(f"first calls of the 2 kernels + 2 probes (compile or cache load): {first_calls:.2f} s")
    print("\ncompiled kernels (mfi_drake.robot.chain_dynamics)")
    for name, function in kernels.items():
        print(f"  {name:<48s} {median_us_per_call(function, calls, batch=20):8.2f}")
    loop_calls = 20 * calls
    in_loop = {
        "kinematics": lambda c: _loop_kinematics(qs, vs, arrays, R_WT, p_WT, J, Jdot, V, c),
        "inverse_dynamics, with gravity": lambda c: _loop_inverse_dynamics(
            qs, vs, vds, True, arrays, tau, c),
        "probe: np.empty((7, 15)) alone": lambda c: _loop_alloc(n, c),
    }
    print("\nthe same kernels called from a compiled loop (no dispatch), best-of-15 ns per call")
    for name, function in in_loop.items():
        print(f"  {name:<48s} {_in_loop_ns(function, loop_calls):8.0f}")
    print("\nDrake pybind (each '+' row includes the set; the call alone = row - set)")
    for name, function in drake.items():
        print(f"  {name:<48s} {median_us_per_call(function, calls, batch=20):8.2f}")


if __name__ == "__main__":
    main()
