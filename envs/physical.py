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

What the env knows about its own data (it knows the dynamics, so these are exact):
- `move_outcomes(states, actions)` / `contacts(states, actions)`: per transition, whether the move
  stays, moves freely, hits the wall, pushes or is blocked by another object (`outcome_names`); a
  contact is a push or a block, the transitions in which another object decides the outcome. `step`
  reports it as `info["contact"]`.
- `empirical_edge_information(states, actions)`: each edge's CMI on a given set of (s, a), e.g. a
  run's replay or one stage of it; `edge_information(samples, seed)` is the same on random-action
  data (`random_transitions`).
- `scripted_policy(seed)`: a contact-seeking collection policy (after CDL's ScriptedPhysical), the
  reference for how much a policy that seeks contacts can reveal.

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
# what a move does (`move_outcomes`); a contact is PUSH or BLOCKED
OUTCOMES = ("stay", "free", "wall", "push", "blocked")
STAY, FREE, WALL, PUSH, BLOCKED = range(len(OUTCOMES))
_DELTAS = np.array(MOVES, np.int64)  # (5, 2)


class PhysicalEnv(SeededEnv):
    metadata = {"render_modes": []}
    outcome_names = OUTCOMES  # the names of `move_outcomes`' codes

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
    def _move(self, pos: list[list[int]], occ: list[list[int]], i: int, move: int) -> int:
        """Apply object i's move in place and return its outcome code (scalar Python: faster than
        numpy for one object; `_step_batch` is the same rule on arrays, tested to agree)."""
        dx, dy = MOVES[move]
        if dx == 0 and dy == 0:
            return STAY
        x, y = pos[i]
        tx, ty = x + dx, y + dy
        if not (0 <= tx < self.width and 0 <= ty < self.height):
            return WALL
        other = occ[tx][ty]
        if other >= 0:
            if self._weight[other] >= self._weight[i]:  # heavier (or equal) blocks
                return BLOCKED
            bx, by = tx + dx, ty + dy
            if not (0 <= bx < self.width and 0 <= by < self.height) or occ[bx][by] >= 0:
                return BLOCKED  # wall, or a second object behind the pushed one
            occ[bx][by] = other
            pos[other] = [bx, by]
            outcome = PUSH
        else:
            outcome = FREE
        occ[tx][ty] = i
        occ[x][y] = -1
        pos[i] = [tx, ty]
        return outcome

    def _step_batch(self, pos: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The move rule on B states at once: pos (B, N, 2) int, actions (B,) int ->
        (next pos (B, N, 2), outcome codes (B,) int8)."""
        B = len(pos)
        rows = np.arange(B)
        obj, move = np.divmod(np.asarray(actions, np.int64), len(MOVES))
        delta = _DELTAS[move]  # (B, 2)
        size = np.array([self.width, self.height])
        target = pos[rows, obj] + delta
        behind = target + delta  # where a pushed object would go
        moving = move != 0
        in_grid = ((target >= 0) & (target < size)).all(-1)
        at_target = (pos == target[:, None]).all(-1)  # (B, N); the mover is never there when moving
        occupied = moving & in_grid & at_target.any(1)
        other = at_target.argmax(1)
        behind_free = ((behind >= 0) & (behind < size)).all(-1) & ~(pos == behind[:, None]).all(-1).any(1)
        pushes = occupied & (self.weights[other] < self.weights[obj]) & behind_free
        free = moving & in_grid & ~occupied
        nxt = pos.copy()
        nxt[rows[pushes], other[pushes]] = behind[pushes]
        go = free | pushes
        nxt[rows[go], obj[go]] = target[go]
        outcome = np.full(B, STAY, np.int8)
        outcome[moving & ~in_grid] = WALL
        outcome[free] = FREE
        outcome[occupied] = BLOCKED
        outcome[pushes] = PUSH
        return nxt, outcome

    def _positions(self, states) -> np.ndarray:
        """(M, 2N) observation-like states -> (M, N, 2) int64 positions, checked."""
        states = np.asarray(states, np.float64)
        d = 2 * self.num_objects
        if states.ndim != 2 or states.shape[1] != d:
            raise ValueError(f"states must have shape (M, {d}); got {states.shape}")
        pos = np.rint(states).astype(np.int64).reshape(len(states), self.num_objects, 2)
        if (np.any(pos != states.reshape(pos.shape)) or np.any(pos < 0)
                or np.any(pos[..., 0] >= self.width) or np.any(pos[..., 1] >= self.height)):
            raise ValueError(f"states must hold integer cells with 0 <= x < {self.width}, "
                             f"0 <= y < {self.height}")
        return pos

    def _actions(self, actions, m: int) -> np.ndarray:
        actions = np.asarray(actions).reshape(-1)
        if len(actions) != m:
            raise ValueError(f"got {len(actions)} actions for {m} states")
        n = self.action_space.n
        if np.any(actions != np.round(actions)) or np.any(actions < 0) or np.any(actions >= n):
            raise ValueError(f"actions must be ints in [0, {self.action_space.n})")
        return actions.astype(np.int64)

    def move_outcomes(self, states, actions) -> np.ndarray:
        """(M,) int8 outcome codes (index into `OUTCOMES`: stay, free, wall, push, blocked) of the
        moves `actions` (M,) made from `states` (M, 2N), observation layout."""
        pos = self._positions(states)
        return self._step_batch(pos, self._actions(actions, len(pos)))[1]

    def contacts(self, states, actions) -> np.ndarray:
        """(M,) bool: the move pushes another object or is blocked by one (a lighter object with
        the wall or another object behind it blocks too). In these transitions another object
        decides the outcome; elsewhere it matters only by not being in the way, which carries
        little information. So their share is what makes the object-object edges visible."""
        outcome = self.move_outcomes(states, actions)
        return (outcome == PUSH) | (outcome == BLOCKED)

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

    def _info(self, distance: float, contact: bool = False) -> dict[str, Any]:
        return {"goal": self._goal.copy(), "distance": distance, "success": distance == 0.0,
                "contact": contact}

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
        outcome = self._move(self._pos, self._occ, *divmod(a, len(MOVES)))
        self._t += 1
        distance = self._distance()
        return (self._obs(), self.max_reward - distance, False, self._t >= self.episode_length,
                self._info(distance, outcome in (PUSH, BLOCKED)))

    # ----- what the env knows about data -----
    def random_transitions(self, samples: int = 5000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(states (M, 2N) float32, actions (M,) int64) of random-action collection: uniform reset,
        uniformly random actions, `episode_length`-step episodes, on its own RNG (the env's episode
        is untouched)."""
        rng = np.random.default_rng(seed)
        states, actions = [], []
        pos, t = None, self.episode_length
        for _ in range(samples):  # a walk: each state follows from the last
            if t >= self.episode_length:
                pos, t = self._random_positions(rng), 0
            a = int(rng.integers(self.action_space.n))
            states.append(np.ravel(pos))
            actions.append(a)
            pos = [p.copy() for p in pos]
            self._move(pos, self._occupancy(pos), *divmod(a, len(MOVES)))
            t += 1
        return (np.array(states, np.float32).reshape(samples, 2 * self.num_objects),
                np.array(actions, np.int64))

    def edge_information(self, samples: int = 5000, seed: int = 0) -> np.ndarray:
        """(2N, 2N + 1) population CMI in nats of every one-step edge under random-action collection:
        `empirical_edge_information` on `random_transitions(samples, seed)`. Under random actions
        the state is uniform over the placements with distinct cells, so the uniform reference of
        the dropped input is the true conditional and this is the population CMI, exact up to the
        sampled (s, a). It says which edges of the all-ones `true_graph` a CMI threshold can see at
        all under random collection: most carry 0.002-0.03 nats, because another object matters only
        when it is next to the mover."""
        return self.empirical_edge_information(*self.random_transitions(samples, seed))

    def empirical_edge_information(self, states, actions, chunk: int = 1024) -> np.ndarray:
        """(2N, 2N + 1) CMI in nats of every one-step edge (layout of `true_graph`, last column the
        action) on the transitions (states (M, 2N), actions (M,)), e.g. those a run collected:

            I(j -> i) = mean over (s, a) of -log q(s_i(t+1) = f_i(s, a) | s_{-j}, a),

        where q draws s_j uniformly over the values that leave the cells distinct (the action:
        uniformly over all actions). The mean is over the given data; the dropped input's reference
        is uniform, the random-collection conditional, because a replay cannot give the data's own
        conditional p(s_j | s_{-j}, a) (each context appears about once). So this measures how much
        each input decides the outcome at the states and moves the data visit: contacts make the
        object-object edges strong. Deterministic dynamics make it exact for the given (s, a).
        Vectorised over samples, inputs and values, `chunk` samples at a time."""
        pos = self._positions(states)
        acts = self._actions(actions, len(pos))
        d = 2 * self.num_objects
        if len(pos) == 0:
            raise ValueError("no transitions given")
        total = np.zeros((d, d + 1))
        for start in range(0, len(pos), chunk):
            total += self._information_sums(pos[start:start + chunk], acts[start:start + chunk])
        return total / len(pos)

    def _information_sums(self, pos: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Sum over the M given transitions of -log q(s_i(t+1) | s_{-j}, a), as (d, d + 1)."""
        M, n = pos.shape[:2]
        d, n_actions = 2 * n, self.action_space.n
        flat = pos.reshape(M, d)
        truth = self._step_batch(pos, actions)[0].reshape(M, 1, 1, d)
        # state inputs: every coordinate j set to every value v -> (M, d, V, d)
        values = max(self.width, self.height)
        alt = np.broadcast_to(flat[:, None, None, :], (M, d, values, d)).copy()
        j_idx = np.arange(d)
        alt[:, j_idx, :, j_idx] = np.arange(values)  # alt[m, j, v, j] = v
        sizes = np.tile([self.width, self.height], n)
        cells = alt.reshape(M, d, values, n, 2)
        same_cell = (cells[..., :, None, :] == cells[..., None, :, :]).all(-1)  # (M, d, V, n, n)
        distinct = same_cell.sum((-1, -2)) == n  # only the diagonal
        valid = distinct & (np.arange(values)[None, None, :] < sizes[None, :, None])  # (M, d, V)
        moved = self._step_batch(cells.reshape(-1, n, 2), np.repeat(actions, d * values))[0]
        agree = (moved.reshape(M, d, values, d) == truth) & valid[..., None]
        p_state = agree.sum(2) / valid.sum(2)[..., None]  # (M, j, i); the true value is always valid
        # the action input: every action from the same state -> (M, A, d)
        every = np.arange(n_actions)
        moved = self._step_batch(np.repeat(pos, n_actions, axis=0), np.tile(every, M))[0]
        p_action = (moved.reshape(M, n_actions, d) == truth.reshape(M, 1, d)).mean(1)  # (M, i)
        out = np.empty((d, d + 1))
        out[:, :d] = -np.log(p_state).sum(0).T
        out[:, d] = -np.log(p_action).sum(0)
        return out

    def scripted_policy(self, seed: int | None = None) -> ScriptedPusher:
        """A contact-seeking collection policy for envs of this geometry (`ScriptedPusher`)."""
        return ScriptedPusher(self, seed)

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


class ScriptedPusher:
    """Contact-seeking collection on Physical, after CDL's ScriptedPhysical: pick a mover, another
    object and a direction; walk the mover along a shortest path around the other objects to the
    cell behind that object, then move it in the direction `pushes` times (a push, or a block where
    the object is heavier or has something behind it: contacts either way); then pick anew. When
    the object cannot be approached from behind (it sits against the wall there, or the cell it
    would be pushed into is taken) it is first moved towards the grid centre.

        policy = env.unwrapped.scripted_policy(seed)
        actions = policy.act(obs (E, 2N), is_first (E,))   # -> (E,) int64

    One plan per env index, dropped when `is_first` marks a new episode. It uses only the env's
    geometry and move rule, never its episode, so one policy serves any number of envs.
    """

    def __init__(self, env: PhysicalEnv, seed: int | None = None, pushes: int = 4):
        self.env, self.pushes = env, int(pushes)
        self.rng = np.random.default_rng(seed)
        self.plans: dict[int, dict] = {}
        self.max_plan_steps = 2 * (env.width + env.height) + self.pushes  # a stuck plan gives up

    def act(self, obs, is_first=None) -> np.ndarray:
        obs = np.asarray(obs, np.float64).reshape(-1, 2 * self.env.num_objects)
        first = np.ones(len(obs), bool) if is_first is None else np.asarray(is_first, bool).reshape(-1)
        out = np.empty(len(obs), np.int64)
        for k, state in enumerate(obs):
            if first[k]:
                self.plans.pop(k, None)
            pos = [tuple(int(v) for v in cell) for cell in np.rint(state).reshape(-1, 2)]
            out[k] = self._act_one(k, pos)
        return out

    def _new_plan(self) -> dict:
        n = self.env.num_objects
        mover = int(self.rng.integers(n))
        target = mover
        if n > 1:  # any other object, uniformly
            target = int(self.rng.integers(n - 1))
            target += int(target >= mover)
        return {"mover": mover, "target": target, "move": int(self.rng.integers(1, len(MOVES))),
                "pushes": self.pushes, "steps": self.max_plan_steps}

    def _act_one(self, k: int, pos: list[tuple[int, int]]) -> int:
        env, moves = self.env, len(MOVES)
        plan = self.plans.get(k)
        if plan is None or plan["pushes"] <= 0 or plan["steps"] <= 0:
            plan = self.plans[k] = self._new_plan()
        plan["steps"] -= 1
        mover, target, move = plan["mover"], plan["target"], plan["move"]
        if mover == target:  # one object: nothing to push, walk it into the walls
            return mover * moves + move
        dx, dy = MOVES[move]
        tx, ty = pos[target]
        behind, ahead = (tx - dx, ty - dy), (tx + dx, ty + dy)
        if not self._inside(behind) or (ahead in pos and pos.index(ahead) != mover):
            centre = (env.width // 2, env.height // 2)
            step = self._step_towards(pos, target, centre)
            if step is not None:
                return target * moves + step
        if pos[mover] != behind:
            step = self._step_towards(pos, mover, behind)
            if step is not None:
                return mover * moves + step
            plan["pushes"] = 0  # unreachable: pick anew next step, take a random move now
            return mover * moves + int(self.rng.integers(1, moves))
        plan["pushes"] -= 1
        return mover * moves + move

    def _inside(self, cell: tuple[int, int]) -> bool:
        return 0 <= cell[0] < self.env.width and 0 <= cell[1] < self.env.height

    def _step_towards(self, pos: list[tuple[int, int]], obj: int, goal: tuple[int, int]) -> int | None:
        """The first move (1-4) of a shortest path of object `obj` to `goal` through free cells
        (breadth-first from the goal), or None if it is there already or cannot get there."""
        if pos[obj] == goal:
            return None
        blocked = set(pos) - {pos[obj]}
        if goal in blocked:
            return None
        dist = {goal: 0}
        frontier = [goal]
        while frontier:
            nxt = []
            for x, y in frontier:
                for dx, dy in MOVES[1:]:
                    cell = (x + dx, y + dy)
                    if self._inside(cell) and cell not in dist and cell not in blocked:
                        dist[cell] = dist[(x, y)] + 1
                        nxt.append(cell)
            frontier = nxt
        x, y = pos[obj]
        options = [(dist[(x + dx, y + dy)], m) for m, (dx, dy) in enumerate(MOVES) if m > 0
                   and (x + dx, y + dy) in dist]
        return min(options)[1] if options else None
