"""Step many systems together through the compiled model, with no per-call conversion.

`BatchDynamics` owns column-major arrays (one column per system) bound once to a native CasADi
function buffer, so one control interval of a whole population is a single C call. With
`beacons` given, the sensor models (`sim_hil.sensors`) run in that same call.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from craterhaul.model import CONSTANT_NAMES, InputLayout, StateLayout, build_step_function
from craterhaul.native import compile_function
from sim_hil.sensors import SensorLayout, build_sensor_function


@lru_cache(maxsize=64)
def _step_function(robots: int, dt: float, substeps: int, scheme: str, batch: int,
                   beacons: int | None = None) -> ca.Function:
    single = build_step_function(robots, dt, substeps, scheme)
    # An unrolled interval (SX) is inlined with the sensors into one expression; a looped one (MX) is called.
    arguments = single.sx_in() if single.is_a("SXFunction") else single.mx_in()
    outputs = single.call(arguments)
    names_in, names_out = single.name_in(), single.name_out()
    name = single.name()
    if beacons is not None:
        sense = build_sensor_function(robots, beacons, dt * substeps)
        symbolic = sense.sx_in if single.is_a("SXFunction") else sense.mx_in
        parameters, noise = symbolic("parameters"), symbolic("noise")
        state_next, tensions, loads = outputs
        readings = sense(arguments[0], state_next, arguments[1], tensions, loads, parameters, noise)
        arguments, outputs = [*arguments, parameters, noise], [*outputs, readings]
        names_in, names_out = [*names_in, "parameters", "noise"], [*names_out, "readings"]
        name = f"{name}_{sense.name()}"
    single = ca.Function(name, arguments, outputs, names_in, names_out, {"cse": True})
    if batch == 1:
        return compile_function(single)
    # The generated C loops over the systems calling one copy of the single-system code.
    mapped = single.map(batch)
    arguments = mapped.mx_in()
    return compile_function(ca.Function(f"{single.name()}_b{batch}", arguments, mapped.call(arguments)))


class BatchDynamics:
    """`batch` systems of `robots` robots, advanced one control interval per `advance()` call.

    Arrays (views you may read and write between calls; index [system, ...]):
      state (B x state size), inputs (B x input size), constants (B x constants),
      tensions (B x N), grip_loads (B x N); views of the inputs: thrust, anchor, capacity, nodes and
      surface (B x (N + 1) x 3, each body's tangent plane c, a, b; zeros are the paper's plane).
    """

    def __init__(self, robots: int, batch: int, dt: float, substeps: int, scheme: str = "verlet",
                 beacons: int | None = None):
        """`beacons`: sense too, with this many beacons; adds sensor_parameters (B x P), noise and
        readings (B x N x columns, see `SensorLayout`): fill noise before `advance`, read readings after."""
        self.robots, self.batch, self.dt, self.substeps = robots, batch, dt, substeps
        self.layout = StateLayout(robots)
        self.input_layout = InputLayout(robots)
        self._function = _step_function(robots, dt, substeps, scheme, batch, beacons)
        # (B x n) C-order arrays are (n x B) column-major buffers: what CasADi expects.
        self.state = np.zeros((batch, self.layout.size))
        self._state_next = np.zeros_like(self.state)
        self.inputs = np.zeros((batch, self.input_layout.size))
        self.constants = np.zeros((batch, len(CONSTANT_NAMES)))
        self.tensions = np.zeros((batch, robots))
        self.grip_loads = np.zeros((batch, robots))
        self._buffer, self._trigger = self._function.buffer()
        arguments = [self.state, self.inputs, self.constants]
        results = [self._state_next, self.tensions, self.grip_loads]
        if beacons is not None:
            sensing = self.sensor_layout = SensorLayout(robots, beacons)
            self.sensor_parameters = np.zeros((batch, sensing.parameter_size))
            self.noise = np.zeros((batch, robots, sensing.noise_columns))
            self.readings = np.zeros((batch, robots, sensing.reading_columns))
            arguments += [self.sensor_parameters, self.noise]
            results.append(self.readings)
        for index, array in enumerate(arguments):
            self._buffer.set_arg(index, memoryview(array.reshape(-1)))
        for index, array in enumerate(results):
            self._buffer.set_res(index, memoryview(array.reshape(-1)))
        slices = self.layout.slices()
        self.slices = slices
        inputs = self.input_layout.slices()
        self.thrust = self.inputs[:, inputs["thrust"]].reshape(batch, robots, 3)
        self.anchor = self.inputs[:, inputs["anchor"]].reshape(batch, robots, 2)
        self.capacity = self.inputs[:, inputs["capacity"]]
        self.nodes = self.inputs[:, inputs["nodes"]].reshape(batch, robots, 2)
        # Each body's tangent plane (c, a, b): z = c + a x + b y (robots, then the payload); zeros: the plane.
        self.surface = self.inputs[:, inputs["surface"]].reshape(batch, robots + 1, 3)
        for view in (self.thrust, self.anchor, self.capacity, self.nodes, self.surface):
            assert np.shares_memory(view, self.inputs)  # writes must reach the bound buffer

    def view(self, name: str) -> np.ndarray:
        """A view of one part of the state: r, v (B x N x 3), R, V (B x 3), phi, omega, hold (B x ...)."""
        part = self.state[:, self.slices[name]]
        if name in ("r", "v"):
            return part.reshape(self.batch, self.robots, 3)
        return part

    def advance(self) -> None:
        """One control interval (`substeps` steps of `dt`) for every system, inputs held."""
        self._trigger()
        self.state[...] = self._state_next
