"""Physical: weighted block pushing on a grid (Ke et al. 2021, as used by CDL/ECL).

N objects on a W x H grid, at distinct cells; object i weighs N - i (obj0 is the heaviest). The
action a = i * 5 + m moves object i by m in (stay, W, N, E, S) with W = -x, E = +x, N = +y, S = -y.
A move
- into a free cell succeeds;
- into a cell holding a lighter object pushes it one cell on, if that cell is inside the grid and
  free (never two objects: a lighter object with another object behind it blocks);
- into a cell holding a heavier object, or out of the grid, does nothing.

State: (x, y) of each object, categorical W resp. H, obs order obj0_x, obj0_y, obj1_x, ... (class
indices as floats). Task "Push": dense reward = (W + H - 2) - mean L1 distance of the objects to
their goal cells, in [0, W + H - 2]; the goal is the state after 30 random moves applied to a copy
at reset, which uses none of the episode's steps (the CDL version lost 30 of its 100). Episodes are
truncated after `episode_length` agent steps.

One-step graph (`true_graph`, verified by intervention in the tests): with N >= 2 every coordinate
at t+1 depends on every coordinate at t and on the action. E.g. x_i(t+1) depends on y_j(t) for any
j != i because j at i's target cell blocks i (j heavier, or j lighter but pushed into the wall)
while j one row away does not; x_i(t+1) depends on y_i(t) because i's row decides which cell it
moves into; the weights only decide who can push whom, not whether positions matter. This needs
W, H >= 3 (on a 2-wide grid x_j cannot move to free i's target without landing on i) and
num_objects <= W * H - 2 (two free cells to move the blocker away); both are enforced. With N = 1,
x depends only on x and y only on y (walls are the only obstacles).

`set_state(obs)` puts the env into a given state (tests, data generation).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from envs.base import SeededEnv, categorical

MOVES = ((0, 0), (-1, 0), (0, 1), (1, 0), (0, -1))  # stay, W, N, E, S as (dx, dy)
MOVE_NAMES = ("stay", "W", "N", "E", "S")
N_GOAL_MOVES = 30


class PhysicalEnv(SeededEnv):
    metadata = {"render_modes": []}

    def __init__(self, seed: int | None = None, width: int = 5, height: int = 5, num_objects: int = 5,
                 episode_length: int = 100):
        super().__init__(seed)
        for name, value in (("width", width), ("height", height)):
            if not (isinstance(value, (int, np.integer)) and value >= 3):
                raise ValueError(f"{name} must be an int >= 3; got {value!r}")
        w, h = int(width), int(height)
        if not (isinstance(num_objects, (int, np.integer)) and 1 <= num_objects <= w * h - 2):
            raise ValueError(f"num_objects must be an int in [1, width * height - 2 = {w * h - 2}]; "
                             f"got {num_objects!r}")
        if not (isinstance(episode_length, (int, np.integer)) and episode_length >= 1):
            raise ValueError(f"episode_length must be an int >= 1; got {episode_length!r}")
        n = int(num_objects)
        self.width, self.height, self.num_objects = w, h, n
        self.episode_length = int(episode_length)
        self.weights = n - np.arange(n)  # distinct; obj0 heaviest
        self._weight = self.weights.tolist()  # Python ints for the scalar move logic
        self.variables = []
        for i in range(n):
            self.variables += [categorical(f"obj{i}_x", w, group=f"obj{i}"),
                               categorical(f"obj{i}_y", h, group=f"obj{i}")]
        self.action_variables = [categorical("action", n * len(MOVES))]
        self.true_graph = self._true_graph()
        high = np.tile(np.array([w - 1, h - 1], np.float32), n)
        self.observation_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
        self.action_space = spaces.Discrete(n * len(MOVES))
        self.max_reward = float(w + h - 2)

        self._pos: list[list[int]] = []  # [x, y] per object
        self._occ: list[list[int]] = []  # [x][y] -> object index, -1 when free
        self._goal = np.zeros((n, 2), np.int64)
        self._t = 0

    def _true_graph(self) -> np.ndarray:
        """(2N, 2N + 1) one-step dependency; see the module docstring for the argument."""
        n = self.num_objects
        if n >= 2:
            return np.ones((2 * n, 2 * n + 1), np.uint8)
        g = np.zeros((2, 3), np.uint8)
        g[0, 0] = g[1, 1] = 1
        g[:, -1] = 1
        return g

    # ----- dynamics -----
    def _move(self, pos: list[list[int]], occ: list[list[int]], i: int, move: int) -> None:
        """Apply object i's move in place (scalar Python: faster than numpy for one object)."""
        dx, dy = MOVES[move]
        if dx == 0 and dy == 0:
            return
        x, y = pos[i]
        tx, ty = x + dx, y + dy
        if not (0 <= tx < self.width and 0 <= ty < self.height):
            return
        other = occ[tx][ty]
        if other >= 0:
            if self._weight[other] >= self._weight[i]:  # heavier (or equal) blocks
                return
            bx, by = tx + dx, ty + dy
            if not (0 <= bx < self.width and 0 <= by < self.height) or occ[bx][by] >= 0:
                return  # wall, or a second object behind the pushed one
            occ[bx][by] = other
            pos[other] = [bx, by]
        occ[tx][ty] = i
        occ[x][y] = -1
        pos[i] = [tx, ty]

    def _occupancy(self, pos: list[list[int]]) -> list[list[int]]:
        occ = [[-1] * self.height for _ in range(self.width)]
        for i, (x, y) in enumerate(pos):
            occ[x][y] = i
        return occ

    def _random_positions(self, rng: np.random.Generator) -> list[list[int]]:
        """[x, y] per object at distinct uniformly random cells (the reset distribution)."""
        cells = rng.choice(self.width * self.height, self.num_objects, replace=False)
        return [[int(c) // self.height, int(c) % self.height] for c in cells]

    # ----- gym API -----
    def _obs(self) -> np.ndarray:
        return np.array(self._pos, np.float32).ravel()

    def _distance(self) -> float:
        return float(np.abs(np.array(self._pos) - self._goal).sum(1).mean())

    def _info(self, distance: float) -> dict[str, Any]:
        return {"goal": self._goal.copy(), "distance": distance, "success": distance == 0.0}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._seed_reset(seed)
        self._pos = self._random_positions(self.np_random)
        self._occ = self._occupancy(self._pos)
        goal_pos = [p.copy() for p in self._pos]
        goal_occ = self._occupancy(goal_pos)
        for a in self.np_random.integers(0, self.action_space.n, N_GOAL_MOVES):
            self._move(goal_pos, goal_occ, *divmod(int(a), len(MOVES)))
        self._goal = np.array(goal_pos, np.int64)
        self._t = 0
        return self._obs(), self._info(self._distance())

    def step(self, action):
        a = int(action)
        if not 0 <= a < self.action_space.n:
            raise ValueError(f"action must be an int in [0, {self.action_space.n}) = object * 5 + move "
                             f"({', '.join(MOVE_NAMES)}); got {action!r}")
        self._move(self._pos, self._occ, *divmod(a, len(MOVES)))
        self._t += 1
        distance = self._distance()
        return (self._obs(), self.max_reward - distance, False, self._t >= self.episode_length,
                self._info(distance))

    def edge_information(self, samples: int = 5000, seed: int = 0) -> np.ndarray:
        """(2N, 2N + 1) population CMI in nats of every one-step edge under random-action collection
        (uniform reset, uniformly random actions, `episode_length`-step episodes): the information a
        perfect model gains about s_i(t+1) from input j given all other inputs,
            I(j -> i) = E_{s,a}[-log p(s_i(t+1) = f_i(s, a) | s_{-j}, a)],
        with s_j marginalised uniformly over the values that leave the cells distinct (the action over
        all actions). The dynamics are deterministic, so this is exact up to the sampled (s, a). It
        says which edges of the all-ones `true_graph` a CMI threshold can see at all: most carry
        0.002-0.03 nats, because another object matters only when it is next to the mover.
        Runs on its own RNG and a copy of the state; the env's episode is untouched."""
        n, d, moves = self.num_objects, 2 * self.num_objects, len(MOVES)
        rng = np.random.default_rng(seed)
        sizes = (self.width, self.height)
        cmi = np.zeros((d, d + 1))

        def next_state(flat: np.ndarray, a: int) -> np.ndarray:
            pos = flat.reshape(n, 2).tolist()
            self._move(pos, self._occupancy(pos), *divmod(a, moves))
            return np.array(pos).ravel()

        pos, t = None, self.episode_length
        for _ in range(samples):
            if t >= self.episode_length:
                pos, t = np.array(self._random_positions(rng)).ravel(), 0
            a = int(rng.integers(self.action_space.n))
            truth = next_state(pos, a)  # (d,)
            for j in range(d + 1):
                if j < d:
                    alternatives = []
                    for v in range(sizes[j % 2]):
                        alt = pos.copy()
                        alt[j] = v
                        if len(set(map(tuple, alt.reshape(n, 2).tolist()))) == n:
                            alternatives.append(next_state(alt, a))
                else:
                    alternatives = [next_state(pos, b) for b in range(self.action_space.n)]
                cmi[:, j] -= np.log((np.stack(alternatives) == truth).mean(0))
            pos, t = truth, t + 1
        return cmi / samples

    def set_state(self, obs) -> None:
        """Put the env into the state `obs` (an observation vector); the episode clock is unchanged."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != self.observation_space.shape:
            raise ValueError(f"state must have shape {self.observation_space.shape}; got {obs.shape}")
        pos = obs.reshape(self.num_objects, 2)
        if (np.any(pos != np.round(pos)) or np.any(pos < 0) or np.any(pos[:, 0] >= self.width)
                or np.any(pos[:, 1] >= self.height)):
            raise ValueError(f"positions must be integers with 0 <= x < {self.width}, "
                             f"0 <= y < {self.height}; got {pos.tolist()}")
        if len({(int(x), int(y)) for x, y in pos}) != self.num_objects:
            raise ValueError(f"objects must be at distinct cells; got {pos.tolist()}")
        self._pos = pos.astype(int).tolist()
        self._occ = self._occupancy(self._pos)
