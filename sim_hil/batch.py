"""Step many systems together through the compiled model, with no per-call conversion.

`BatchDynamics` owns column-major arrays (one column per system) bound once to a native CasADi
function buffer, so one control interval of a whole population is a single C call. With
`beacons` given, the sensor models (`sim_hil.sensors`) run in that same call.
"""

from __future__ import annotations

import sys
from functools import lru_cache

import casadi as ca
import numpy as np

import craterhaul.model
import sim_hil.sensors
from craterhaul.model import CONSTANT_NAMES, InputLayout, StateLayout, build_step_function
from craterhaul.native import compile_function, compiled_by_recipe, recipe_of
from craterhaul.terrain import Terrain
from sim_hil.sensors import SensorLayout, build_sensor_function


def surface_lookup_function(robots: int, nx: int, ny: int) -> ca.Function:
    """(state, grid, table) -> surface ((N + 1) x 3: c, a, b of each body's tangent plane z = c + a x + b y).

    grid: the node x then y coordinates (nx + ny); table: `Terrain.plane_table` (d, dd/dx, dd/dy per node).
    Bilinear (CasADi's linear interpolant), as `Terrain.plane_coefficients`; a body off the grid gets the
    plane at the nearest edge point. The terrain's numbers are arguments: only the grid's shape is built in.
    """
    interpolant = ca.interpolant("relief", "linear", [nx, ny], 3)
    layout = StateLayout(robots)
    state, grid, table = ca.MX.sym("state", layout.size), ca.MX.sym("grid", nx + ny), ca.MX.sym("table", 3 * nx * ny)
    s = layout.slices()
    bodies = [state[s["r"].start + 3 * i:s["r"].start + 3 * i + 2] for i in range(robots)] + [state[s["R"]][0:2]]
    planes = []
    for xy in bodies:
        x = ca.fmin(ca.fmax(xy[0], grid[0]), grid[nx - 1])
        y = ca.fmin(ca.fmax(xy[1], grid[nx]), grid[nx + ny - 1])
        relief = interpolant(ca.vertcat(x, y), grid, table)
        planes.append(ca.vertcat(relief[0] - relief[1] * x - relief[2] * y, relief[1], relief[2]))
    return ca.Function(f"surface_lookup_n{robots}_{nx}x{ny}", [state, grid, table], [ca.vertcat(*planes)],
                       ["state", "grid", "table"], ["surface"])


def _with_surface_lookup(single: ca.Function, robots: int, nx: int, ny: int) -> ca.Function:
    """`single` whose surface inputs come from the lookup at the frame's start state; the planes used are an output."""
    arguments = single.mx_in()
    grid, table = ca.MX.sym("grid", nx + ny), ca.MX.sym("table", 3 * nx * ny)
    planes = surface_lookup_function(robots, nx, ny)(arguments[0], grid, table)
    start = InputLayout(robots).slices()["surface"].start
    inputs = ca.vertcat(arguments[1][:start], planes)
    outputs = single.call([arguments[0], inputs, *arguments[2:]])
    return ca.Function(f"{single.name()}_on_{nx}x{ny}", [*arguments, grid, table], [*outputs, planes],
                       [*single.name_in(), "grid", "table"], [*single.name_out(), "surface"])


def _recipe(*arguments: object) -> str:
    """What a step function is made of: the arguments it is built from and the modules that write it."""
    return recipe_of(arguments, (craterhaul.model, sim_hil.sensors, sys.modules[__name__]))


@lru_cache(maxsize=64)
def _step_function(robots: int, dt: float, substeps: int, scheme: str, batch: int,
                   beacons: int | None = None, terrain: bool = True,
                   surface_shape: tuple[int, int] | None = None) -> ca.Function:
    # Loaded by its recipe, the expression is not built again (0.6 s of a process's start on the plane, 1.3 s
    # on a terrain).
    recipe = _recipe(robots, dt, substeps, scheme, batch, beacons, terrain, surface_shape)
    known = compiled_by_recipe(recipe)
    if known is not None:
        return known
    return compile_function(_build_step_function(robots, dt, substeps, scheme, batch, beacons, terrain,
                                                 surface_shape), recipe)


def _build_step_function(robots: int, dt: float, substeps: int, scheme: str, batch: int, beacons: int | None,
                         terrain: bool, surface_shape: tuple[int, int] | None) -> ca.Function:
    """The step (and sensing, and surface lookup) as one CasADi function, before it is compiled."""
    single = build_step_function(robots, dt, substeps, scheme, terrain=terrain)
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
    if surface_shape is not None:
        if batch != 1:
            raise ValueError(f"a surface lookup steps one system, not a batch of {batch}")
        single = _with_surface_lookup(single, robots, *surface_shape)
    if batch == 1:
        return single
    # The generated C loops over the systems calling one copy of the single-system code.
    mapped = single.map(batch)
    arguments = mapped.mx_in()
    return ca.Function(f"{single.name()}_b{batch}", arguments, mapped.call(arguments))


class BatchDynamics:
    """`batch` systems of `robots` robots, advanced one control interval per `advance()` call.

    Arrays (views you may read and write between calls; index [system, ...]):
      state (B x state size), inputs (B x input size), constants (B x constants),
      tensions (B x N), grip_loads (B x N); views of the inputs: thrust, anchor, capacity, nodes and
      surface (B x (N + 1) x 3, each body's tangent plane c, a, b; zeros are the paper's plane).
    """

    def __init__(self, robots: int, batch: int, dt: float, substeps: int, scheme: str = "verlet",
                 beacons: int | None = None, terrain: bool = True, surface: Terrain | None = None):
        """`beacons`: sense too, with this many beacons; adds sensor_parameters (B x P), noise and
        readings (B x N x columns, see `SensorLayout`): fill noise before `advance`, read readings after.
        `terrain` False: the paper's plane only, the surface inputs unread (what the plant runs on a plane
        terrain: the same numbers as zero surface inputs, in 5.1 instead of 6.2 us a 3-robot frame).
        `surface` (batch 1): each advance first takes every body's tangent plane on this slope-frame terrain
        where it is (`surface_lookup_function`, in the same native call); `surface` is then those planes, an
        output, and the inputs' surface part is not read."""
        self.robots, self.batch, self.dt, self.substeps = robots, batch, dt, substeps
        self.layout = StateLayout(robots)
        self.input_layout = InputLayout(robots)
        shape = None if surface is None else surface.shape[::-1]  # (nx, ny)
        self._function = _step_function(robots, dt, substeps, scheme, batch, beacons, terrain, shape)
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
        if surface is not None:
            # Bound to the terrain's own table (no copy); the planes used land in surface_used.
            self._surface_grid = np.concatenate(surface.node_coordinates())
            self._surface_table = np.frombuffer(surface.plane_table, dtype=float)
            self.surface_used = np.zeros((batch, robots + 1, 3))
            arguments += [self._surface_grid, self._surface_table]
            results.append(self.surface_used)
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
        if surface is not None:
            self.surface = self.surface_used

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
