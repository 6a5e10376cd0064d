"""Chemical colour-change env (Ke et al. 2021, as used by CDL/ECL).

N objects, each with a colour (categorical, C classes) and a 2-D position that is pure noise,
redrawn iid N(0, 1) * ood_scale every step (the spurious variables). The action a = i * C + c sets
object i to colour c. A lower-triangular DAG over objects (`object_graph[child, parent]`, parents
have lower indices) says whose colour drives whose; each non-root object's colour mechanism is a
fixed random MLP of its parents' one-hot colours whose softmax output is sampled: one-hot(N*C,
non-parents zeroed) -> ReLU(4N) -> C logits. `graph_seed` seeds the random DAG
(graph_type="random") and the mechanisms; a user `graph=` overrides the structure graph_type names.

Mechanisms (`mechanisms=`), i.e. how hard the instance is:
- "strong" (default): weights orthonormal with unit-norm rows scaled by INPUT_GAIN / sqrt(fan-in),
  OUTPUT_GAIN on the logits, no biases: mostly (not fully) deterministic, output entropy ~0.01-0.3
  nats; redrawn until every DAG edge has `edge_cmi` >= min_edge_cmi (default MIN_EDGE_CMI).
- "cdl": CDL's own sampler (its chemical env): both layers orthogonal with gain 3 (no fan-in
  scaling), biases uniform in [-0.2, 0.2], first draw kept (min_edge_cmi defaults to 0: no floor,
  a positive value redraws as with "strong"). Output entropy ~0.7-1.35 nats (max log C = 1.61 for
  C = 5) and weak edges. With instantaneous=True their `one_step_cmi` matches CDL's env (measured
  there, 5 objects: collider 0.055-0.15, full 0.031-0.15 nats, entropy 0.69-1.16; here, seeds 0-4:
  collider 0.08-0.17, full 0.03-0.16). The published setting is mechanisms="cdl",
  instantaneous=True.

Dynamics (one step, intervened object k with colour c):
- lagged (default): colour_k(t+1) = c; every other non-root v gets colour_v(t+1) ~ MLP_v(parents'
  colours at t); every other root keeps its colour. One-step graph = the DAG for non-roots (no self
  edge: a non-root's next colour does not depend on its own), self edges for roots, action -> every
  colour.
- instantaneous=True (CDL/Ke): colour_k = c, then every descendant of k is resampled within the
  step in topological order from its parents' NEW colours; all other objects keep their colour.
  The one-step graph is then not the DAG (see `_instantaneous_graph`): e.g. chain -> self + action
  only (the sink: action only), collider -> the sink depends on every other colour.

Positions never depend on anything (not even on themselves) and are never parents.

Mechanism strength: an MLP can make a parent nearly irrelevant, and an edge that barely exists
cannot be recovered by a learner. After drawing the weights we compute, per DAG edge u -> v, the
conditional mutual information I(colour_u ; colour_v' | other parents) of the mechanism exactly over
the C values of u, averaged over 256 random contexts of the other parents (`edge_cmi`, nats, in
`dag_edges` order); when the weakest edge is below min_edge_cmi the weights are redrawn from the next
seed of the same deterministic sequence (`mechanism_attempt` records how many draws it took; strong,
N=10 full: weakest ~0.16 nats). `output_entropy` (N,) is each mechanism's mean output entropy over
random colourings (NaN for roots). `one_step_cmi()` gives the CMI of every colour -> colour edge of
`true_graph` under the env's actual one-step dynamics (what a learner's estimate converges to on
uniform states and actions): lower than `edge_cmi`, because an action overwrites the intervened
object's old colour and instantaneous influence passes through resampled intermediates.

Measured, 5 objects, graph_seed 0-4 (min-max nats; one-step = instantaneous=True, true edges):
  strong collider: edge_cmi 0.36-0.64, one-step 0.19-0.39, entropy 0.11-0.18
  strong full:     edge_cmi 0.25-1.00, one-step 0.06-0.40, entropy 0.05-0.31
  cdl collider:    edge_cmi 0.12-0.28, one-step 0.08-0.17, entropy 0.73-0.89
  cdl full:        edge_cmi 0.10-0.38, one-step 0.03-0.16, entropy 0.71-1.34
(10 objects, cdl full, instantaneous, graph_seed 0: the weakest one-step edge is ~0.006 nats, below CDL's 0.02
edge threshold.)

Task "Match": reward = fraction of objects whose colour equals a goal colouring; the goal is the
state after 10 random interventions applied to a copy of the initial state at reset (no episode
steps are used). Episodes are truncated after `episode_length` steps.

Variables in obs order: obj{i}_colour (class index as float), obj{i}_x, obj{i}_y for i = 0..N-1.
`set_state(obs)` puts the env into a given state (tests, data generation).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from envs.base import SeededEnv, categorical, continuous

GRAPH_TYPES = ("chain", "collider", "full", "random")
MECHANISMS = ("strong", "cdl")
MIN_EDGE_CMI = 0.1  # nats; weakest DAG edge allowed with "strong" (CDL's edge threshold is 0.02)
MAX_MECHANISM_ATTEMPTS = 20  # typical need: 1-2; a graph with ~20 parents per object never passes
HIDDEN_PER_OBJECT = 4  # mechanism hidden width = 4 N (as in CDL/Ke)
INPUT_GAIN = 5.0  # "strong": pre-activation scale, divided by sqrt(fan-in): sharp, far-from-additive features
OUTPUT_GAIN = 20.0  # "strong": logit scale: mechanisms mostly (not fully) deterministic
# "cdl": CDL's init taken as is, not tuned: it already lands in CDL's measured ranges (5 objects,
# seeds 0-4, instantaneous one-step CMI of true edges collider 0.08-0.17 / full 0.03-0.16 nats vs
# CDL's 0.055-0.15 / 0.031-0.15; output entropy 0.71-1.34 vs 0.69-1.16)
CDL_GAIN = 3.0  # both layers orthogonal with this gain, not scaled by fan-in
CDL_BIAS = 0.2  # biases uniform in [-CDL_BIAS, CDL_BIAS]
N_ENTROPY_CONTEXTS = 1024  # random colourings averaged over for `output_entropy`
N_GOAL_INTERVENTIONS = 10


def build_object_graph(graph_type: str, num_objects: int, graph_seed: int = 0,
                       edge_prob: float = 0.3) -> np.ndarray:
    """(N, N) uint8 DAG, entry [child, parent] = 1; strictly lower-triangular."""
    n = num_objects
    if graph_type == "chain":
        return np.eye(n, k=-1, dtype=np.uint8)
    if graph_type == "collider":
        g = np.zeros((n, n), np.uint8)
        g[n - 1, : n - 1] = 1
        return g
    if graph_type == "full":
        return np.tril(np.ones((n, n), np.uint8), k=-1)
    if graph_type == "random":
        rng = np.random.default_rng(np.random.SeedSequence(graph_seed, spawn_key=(0,)))
        return np.tril(rng.random((n, n)) < edge_prob, k=-1).astype(np.uint8)
    raise ValueError(f"unknown graph_type {graph_type!r}; valid: {', '.join(GRAPH_TYPES)}")


def validate_object_graph(graph: Any, num_objects: int) -> np.ndarray:
    """A user DAG: an (N, N) 0/1 matrix, strictly lower-triangular ([child, parent], parent < child)."""
    g = np.asarray(graph)
    if g.shape != (num_objects, num_objects):
        raise ValueError(f"graph must be a ({num_objects}, {num_objects}) matrix for num_objects="
                         f"{num_objects}; got shape {g.shape}")
    if not np.all((g == 0) | (g == 1)):
        raise ValueError("graph entries must be 0 or 1")
    if np.any(np.triu(g) != 0):
        raise ValueError("graph must be strictly lower-triangular: entry [child, parent] = 1 needs "
                         "parent < child (no self loops, no edges from higher to lower index)")
    return g.astype(np.uint8)


def _descendants(graph: np.ndarray) -> np.ndarray:
    """(N, N) bool, [a, b] = b is a (strict) descendant of a. Transitive closure by repeated squaring."""
    n = graph.shape[0]
    reach = graph.T.astype(bool)  # [parent, child]
    for _ in range(max(1, int(np.ceil(np.log2(max(n, 2)))))):
        reach = reach | ((reach.astype(np.int64) @ reach.astype(np.int64)) > 0)
    return reach


def _lagged_graph(graph: np.ndarray) -> np.ndarray:
    """(N, N) object-level one-step dependency [v, u] of colour_v(t+1) on colour_u(t), lagged dynamics."""
    n = graph.shape[0]
    roots = graph.sum(1) == 0
    # a root keeps its colour whenever another object is intervened (needs N > 1)
    return (graph.astype(bool) | (np.diag(roots) & (n > 1))).astype(np.uint8)


def _instantaneous_graph(graph: np.ndarray) -> np.ndarray:
    """(N, N) object-level one-step dependency for instantaneous propagation.

    Intervening on k sets k and resamples desc(k) from the new colours; others keep theirs. Then
    colour_v(t+1) depends on colour_u(t)
    - u = v: iff some k != v is not an ancestor of v (v keeps its colour then);
    - u != v: iff for some k with v in desc(k), u is outside {k} U desc(k) and u is a parent of some
      w in desc(k) that is v or an ancestor of v (u's old colour enters the resampling chain).
    """
    n = graph.shape[0]
    desc = _descendants(graph)  # [a, b]: b in desc(a)
    eye = np.eye(n, dtype=bool)
    anc_or_self = desc.T | eye  # [v, w]: w is v or an ancestor of v
    parent = graph.astype(bool)  # [w, u]: u is a parent of w
    # through[k, v, u] = exists w in desc(k) with w in anc_or_self(v) and u in pa(w)
    through = np.einsum("kw,vw,wu->kvu", desc, anc_or_self, parent) > 0
    outside = ~(desc | eye)  # [k, u]: u not in {k} U desc(k)
    cross = (through & desc[:, :, None] & outside[:, None, :]).any(0)
    keeps = (~desc.T & ~eye).any(1)  # [v]: some k != v that is not an ancestor of v
    return (cross | np.diag(keeps)).astype(np.uint8)


def _orthonormal(rng: np.random.Generator, n_in: int, n_out: int) -> np.ndarray:
    """(n_in, n_out) matrix with orthonormal columns (n_in >= n_out) or rows (n_in < n_out)."""
    a = rng.standard_normal((max(n_in, n_out), min(n_in, n_out)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    return q if n_in >= n_out else q.T


class ColourMechanisms:
    """The N fixed random MLPs: one-hot colours of the parents (N*C) -> ReLU(4N) -> C logits.

    W1: (N, N*C, H), rows of non-parents zero, so hidden pre-activation = sum over parents of one
    row per parent (a gather, no matmul), plus b1 (N, H). W2: (N, H, C), plus b2 (N, C).
    kind "strong": unit-norm W1 rows scaled by INPUT_GAIN / sqrt(fan-in), W2 * OUTPUT_GAIN, no bias.
    kind "cdl": CDL's init, orthogonal W1 and W2 with gain CDL_GAIN and uniform biases.
    """

    def __init__(self, graph: np.ndarray, num_colors: int, rng: np.random.Generator, kind: str = "strong"):
        n, c = graph.shape[0], num_colors
        hidden = HIDDEN_PER_OBJECT * n
        w1 = np.stack([_orthonormal(rng, n * c, hidden) for _ in range(n)])
        if kind == "strong":
            fan_in = np.maximum(graph.sum(1), 1)
            w1 /= np.linalg.norm(w1, axis=2, keepdims=True)
            w1 *= (INPUT_GAIN / np.sqrt(fan_in))[:, None, None]
            w2 = OUTPUT_GAIN * np.stack([_orthonormal(rng, hidden, c) for _ in range(n)])
            # zero biases leave the arithmetic bit-identical to the bias-free mechanism
            b1, b2 = np.zeros((n, hidden)), np.zeros((n, c))
        elif kind == "cdl":
            # _orthonormal matches torch's orthogonal_ on the (out, in) Linear weight in both regimes
            w1 *= CDL_GAIN
            w2 = CDL_GAIN * np.stack([_orthonormal(rng, hidden, c) for _ in range(n)])
            b1 = rng.uniform(-CDL_BIAS, CDL_BIAS, (n, hidden))
            b2 = rng.uniform(-CDL_BIAS, CDL_BIAS, (n, c))
        else:
            raise ValueError(f"unknown mechanisms {kind!r}; valid: {', '.join(MECHANISMS)}")
        w1 *= np.repeat(graph, c, axis=1)[:, :, None]  # zero the rows of non-parents
        self.w1, self.w2, self.b1, self.b2 = w1, w2, b1, b2
        self.kind = kind
        self.num_objects, self.num_colors = n, c
        self.offsets = np.arange(n) * c

    def probs(self, colours: np.ndarray, objects: np.ndarray | None = None) -> np.ndarray:
        """colours (B, N) int -> (B, K, C) next-colour probabilities of the K `objects`' mechanisms."""
        objects = np.arange(self.num_objects) if objects is None else objects
        rows = self.offsets + colours  # (B, N) row index into W1 of each object's colour
        pre = self.w1[objects][:, rows, :].sum(axis=2) + self.b1[objects][:, None, :]  # (K, B, H)
        logits = np.einsum("kbh,khc->bkc", np.maximum(pre, 0.0), self.w2[objects]) + self.b2[objects]
        logits -= logits.max(-1, keepdims=True)
        p = np.exp(logits)
        return p / p.sum(-1, keepdims=True)

    def unnormalised_cdf(self, colours: np.ndarray, w1: np.ndarray, w2: np.ndarray, b1: np.ndarray,
                         b2: np.ndarray) -> np.ndarray:
        """Fast one-state path for step(): colours (N,), w1 (K, N*C, H), w2 (K, H, C), b1 (K, H),
        b2 (K, C) of K objects -> (K, C) cumulative sums of exp(logits - max) (sample by comparing
        u * cdf[:, -1])."""
        pre = w1[:, self.offsets + colours, :].sum(1)  # (K, H)
        pre += b1
        np.maximum(pre, 0.0, out=pre)
        logits = np.matmul(pre[:, None, :], w2)[:, 0]  # (K, C)
        logits += b2
        logits -= logits.max(-1, keepdims=True)
        return np.cumsum(np.exp(logits), -1)

    def edge_cmi(self, graph: np.ndarray, rng: np.random.Generator, n_contexts: int = 256) -> np.ndarray:
        """CMI (nats) of each DAG edge u -> v, in np.nonzero(graph) order:
        E_ctx KL(p(v' | ctx) || mean_c p(v' | ctx with u = c)), contexts uniform over colours."""
        n, c = self.num_objects, self.num_colors
        ctx = rng.integers(0, c, (n_contexts, n))
        out = []
        for v in range(n):  # one child at a time keeps memory at (parents * C * contexts) states
            parents = np.nonzero(graph[v])[0]
            if len(parents) == 0:
                continue
            cols = np.broadcast_to(ctx, (len(parents), c, n_contexts, n)).copy()  # (P, C, B, N)
            cols[np.arange(len(parents)), :, :, parents] = np.arange(c)[:, None]
            p = self.probs(cols.reshape(-1, n), np.array([v])).reshape(len(parents), c, n_contexts, c)
            mix = p.mean(1, keepdims=True)
            out.append((p * (np.log(p + 1e-12) - np.log(mix + 1e-12))).sum(-1).mean((1, 2)))
        return np.concatenate(out) if out else np.zeros(0)

    def output_entropy(self, graph: np.ndarray, rng: np.random.Generator,
                       n_contexts: int = N_ENTROPY_CONTEXTS) -> np.ndarray:
        """(N,) mean entropy (nats) of each object's next-colour distribution over colourings uniform
        at random; NaN for roots, which have no mechanism (they keep their colour)."""
        ctx = rng.integers(0, self.num_colors, (n_contexts, self.num_objects))
        p = self.probs(ctx)  # (B, N, C)
        ent = -(p * np.log(p + 1e-12)).sum(-1).mean(0)
        return np.where(graph.sum(1) > 0, ent, np.nan)


class ChemicalEnv(SeededEnv):
    metadata = {"render_modes": []}

    def __init__(self, seed: int | None = None, graph_type: str = "chain", num_objects: int = 5,
                 num_colors: int = 5, graph: Any = None, graph_seed: int = 0, edge_prob: float = 0.3,
                 instantaneous: bool = False, ood_scale: float = 1.0, episode_length: int = 50,
                 mechanisms: str = "strong", min_edge_cmi: float | None = None):
        super().__init__(seed)
        if graph_type not in GRAPH_TYPES:
            raise ValueError(f"unknown graph_type {graph_type!r}; valid: {', '.join(GRAPH_TYPES)}")
        if not (isinstance(mechanisms, str) and mechanisms in MECHANISMS):
            raise ValueError(f"unknown mechanisms {mechanisms!r}; valid: {', '.join(MECHANISMS)}")
        if min_edge_cmi is None:  # "cdl" has no floor, like CDL's sampler
            min_edge_cmi = MIN_EDGE_CMI if mechanisms == "strong" else 0.0
        if isinstance(min_edge_cmi, bool) or not (isinstance(min_edge_cmi, (int, float, np.number))
                                                  and np.isfinite(min_edge_cmi) and min_edge_cmi >= 0):
            raise ValueError(f"min_edge_cmi must be a finite number >= 0 (nats); got {min_edge_cmi!r}")
        if not (isinstance(num_objects, (int, np.integer)) and num_objects >= 2):
            raise ValueError(f"num_objects must be an int >= 2; got {num_objects!r}")
        if not (isinstance(num_colors, (int, np.integer)) and num_colors >= 2):
            raise ValueError(f"num_colors must be an int >= 2; got {num_colors!r}")
        if not 0.0 <= float(edge_prob) <= 1.0:
            raise ValueError(f"edge_prob must be in [0, 1]; got {edge_prob!r}")
        if not (np.isfinite(ood_scale) and ood_scale > 0):
            raise ValueError(f"ood_scale must be a finite number > 0; got {ood_scale!r}")
        if not (isinstance(episode_length, (int, np.integer)) and episode_length >= 1):
            raise ValueError(f"episode_length must be an int >= 1; got {episode_length!r}")
        n, c = int(num_objects), int(num_colors)
        self.num_objects, self.num_colors = n, c
        self.instantaneous = bool(instantaneous)
        self.ood_scale = float(ood_scale)
        self.episode_length = int(episode_length)
        self.graph_type = graph_type
        self.mechanism_kind = mechanisms  # self.mechanisms holds the MLPs themselves
        self.min_edge_cmi = float(min_edge_cmi)
        # `graph` overrides the structure named by graph_type
        self.object_graph = (validate_object_graph(graph, n) if graph is not None
                             else build_object_graph(graph_type, n, graph_seed, edge_prob))
        self.roots = self.object_graph.sum(1) == 0
        desc = _descendants(self.object_graph)
        self._descendants_of = [np.nonzero(desc[k])[0] for k in range(n)]  # ascending = topological
        self._non_roots = np.nonzero(~self.roots)[0]
        self.mechanisms, self.mechanism_attempt, self.edge_cmi = self._draw_mechanisms(graph_seed)
        self.dag_edges = np.argwhere(self.object_graph)  # (E, 2) [child, parent], the order of edge_cmi
        # its own stream: the mechanisms and edge_cmi do not depend on whether this is computed
        self.output_entropy = self.mechanisms.output_entropy(
            self.object_graph, np.random.default_rng(np.random.SeedSequence(graph_seed, spawn_key=(2,))))
        m = self.mechanisms  # contiguous copies for the lagged step
        self._w1_non_roots, self._w2_non_roots = m.w1[self._non_roots], m.w2[self._non_roots]
        self._b1_non_roots, self._b2_non_roots = m.b1[self._non_roots], m.b2[self._non_roots]

        self.variables = []
        for i in range(n):
            self.variables += [categorical(f"obj{i}_colour", c, group=f"obj{i}"),
                               continuous(f"obj{i}_x", 1, group=f"obj{i}"),
                               continuous(f"obj{i}_y", 1, group=f"obj{i}")]
        self.action_variables = [categorical("action", n * c)]
        obj_dep = _instantaneous_graph(self.object_graph) if self.instantaneous else _lagged_graph(
            self.object_graph)
        self.true_graph = self._variable_graph(obj_dep)

        low = np.tile(np.array([0.0, -np.inf, -np.inf], np.float32), n)
        high = np.tile(np.array([c - 1, np.inf, np.inf], np.float32), n)
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(n * c)

        self._colours = np.zeros(n, np.int64)
        self._positions = np.zeros((n, 2))
        self._goal = np.zeros(n, np.int64)
        self._t = 0

    # ----- construction helpers -----
    def _draw_mechanisms(self, graph_seed: int) -> tuple[ColourMechanisms, int, np.ndarray]:
        """Draw until the weakest edge reaches min_edge_cmi; a floor of 0 accepts the first draw."""
        weakest = 0.0
        for attempt in range(MAX_MECHANISM_ATTEMPTS):
            rng = np.random.default_rng(np.random.SeedSequence(graph_seed, spawn_key=(1, attempt)))
            mech = ColourMechanisms(self.object_graph, self.num_colors, rng, self.mechanism_kind)
            cmi = mech.edge_cmi(self.object_graph, rng)
            weakest = float(cmi.min()) if len(cmi) else np.inf
            if self.min_edge_cmi <= 0 or weakest >= self.min_edge_cmi:
                return mech, attempt, cmi
        raise ValueError(f"no {self.mechanism_kind!r} mechanism with every edge's CMI >= "
                         f"{self.min_edge_cmi} nats in {MAX_MECHANISM_ATTEMPTS} draws (last weakest "
                         f"{weakest:.3f}); lower min_edge_cmi, or use fewer objects or a sparser graph "
                         f"(too many parents per object for {self.num_colors} colours)")

    def _variable_graph(self, obj_dep: np.ndarray) -> np.ndarray:
        """Object-level colour dependency (N, N) -> variable-level (3N, 3N + 1) with the action column."""
        n = self.num_objects
        g = np.zeros((3 * n, 3 * n + 1), np.uint8)
        colour_idx = 3 * np.arange(n)
        g[np.ix_(colour_idx, colour_idx)] = obj_dep
        g[colour_idx, -1] = 1
        return g

    # ----- difficulty -----
    def one_step_cmi(self, n_states: int = 64, n_paths: int = 32, seed: int = 0) -> np.ndarray:
        """(N, N) object-level [v, u]: I(colour_u(t) ; colour_v(t+1) | other colours(t), action) in nats,
        colours uniform iid and actions uniform: what a learner's CMI estimate of the edge u -> v of
        `true_graph` converges to on such data. It is lower than `edge_cmi` (the mechanism alone): an
        action on u overwrites u's old colour, and with instantaneous=True a parent's influence may pass
        through resampled intermediates. The diagonal is included.

        Exact for the lagged dynamics and one resampled object; longer instantaneous chains average
        `n_paths` sampled paths (common random numbers across the compared states, so an input with no
        path to v gives exactly 0).
        """
        n, c = self.num_objects, self.num_colors
        rng = np.random.default_rng(seed)
        states = rng.integers(0, c, (n_states, n))
        # per state: itself, then every (u, colour) replacement of it
        alt = np.broadcast_to(states[:, None, None, :], (n_states, n, c, n)).copy()
        alt[:, np.arange(n), :, np.arange(n)] = np.arange(c)
        ctx = np.concatenate([states[:, None], alt.reshape(n_states, n * c, n)], 1)  # (S, A, N)
        eye = np.eye(c)
        cmi = np.zeros((n, n))
        for k in range(n):
            for col in range(c):
                new = ctx.copy()
                new[..., k] = col
                p = eye[new]  # (S, A, N, C): objects the action leaves alone keep their colour
                if not self.instantaneous:
                    movers = self._non_roots[self._non_roots != k]
                    if len(movers):  # resampled from the colours at t, before the action
                        p[..., movers, :] = self.mechanisms.probs(ctx.reshape(-1, n), movers).reshape(
                            n_states, -1, len(movers), c)
                elif len(self._descendants_of[k]):
                    desc = self._descendants_of[k]
                    m = n_paths if len(desc) > 1 else 1
                    u = rng.random((n_states, 1, m, len(desc)))  # shared by a state's replacements
                    paths = np.repeat(new[:, :, None, :], m, axis=2)  # (S, A, M, N)
                    for j, v in enumerate(desc):  # ascending = topological
                        pv = self.mechanisms.probs(paths.reshape(-1, n), np.array([v])).reshape(
                            paths.shape[:3] + (c,))
                        p[..., v, :] = pv.mean(2)
                        draw = (u[..., j, None] > np.cumsum(pv, -1)).sum(-1)
                        paths[..., v] = np.minimum(draw, c - 1)
                base = p[:, 0]  # (S, N, C)
                mix = p[:, 1:].reshape(n_states, n, c, n, c).mean(2)  # (S, U, V, C)
                kl = (base[:, None] * (np.log(base[:, None] + 1e-12) - np.log(mix + 1e-12))).sum(-1)
                cmi += kl.mean(0).T
        cmi /= n * c
        cmi[cmi < 1e-12] = 0.0  # rounding in the mixture of identical distributions leaves ~1e-18
        return cmi

    # ----- dynamics -----
    def _sample(self, cdf: np.ndarray) -> np.ndarray:
        """cdf (K, C) unnormalised cumulative weights -> K class indices (drawn from self.np_random)."""
        u = self.np_random.random(cdf.shape[0]) * cdf[:, -1]
        return np.minimum((u[:, None] > cdf).sum(-1), self.num_colors - 1)

    def _resample_one(self, colours: np.ndarray, v: int) -> int:
        """A new colour for object v sampled from its mechanism given all colours (N,)."""
        m = self.mechanisms
        pre = m.w1[v][m.offsets + colours].sum(0) + m.b1[v]  # (H,)
        logits = np.maximum(pre, 0.0, out=pre) @ m.w2[v] + m.b2[v]  # (C,)
        cdf = np.cumsum(np.exp(logits - logits.max()))
        return min(int(np.searchsorted(cdf, self.np_random.random() * cdf[-1], side="right")),
                   self.num_colors - 1)

    def _transition(self, colours: np.ndarray, action: int) -> np.ndarray:
        """colours (N,) at t, action -> colours at t+1 (the env's RNG drives the sampling)."""
        k, c = divmod(action, self.num_colors)
        new = colours.copy()
        if self.instantaneous:
            new[k] = c
            for v in self._descendants_of[k]:  # ascending index = topological order
                new[v] = self._resample_one(new, v)
        else:
            if len(self._non_roots):
                new[self._non_roots] = self._sample(self.mechanisms.unnormalised_cdf(
                    colours, self._w1_non_roots, self._w2_non_roots, self._b1_non_roots, self._b2_non_roots))
            new[k] = c
        return new

    def _initial_colours(self) -> np.ndarray:
        """Roots uniform, non-roots sampled from their mechanisms in topological order."""
        colours = self.np_random.integers(0, self.num_colors, self.num_objects)
        for v in self._non_roots:
            colours[v] = self._resample_one(colours, v)
        return colours

    def _draw_positions(self) -> np.ndarray:
        return self.np_random.standard_normal((self.num_objects, 2)) * self.ood_scale

    # ----- gym API -----
    def _obs(self) -> np.ndarray:
        obs = np.empty((self.num_objects, 3), np.float32)
        obs[:, 0] = self._colours
        obs[:, 1:] = self._positions
        return obs.ravel()

    def _info(self, matched: int) -> dict[str, Any]:
        return {"goal": self._goal.copy(), "matched": matched, "success": matched == self.num_objects}

    def _matched(self) -> int:
        return int(np.count_nonzero(self._colours == self._goal))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._seed_reset(seed)
        self._colours = self._initial_colours()
        goal = self._colours.copy()
        for a in self.np_random.integers(0, self.action_space.n, N_GOAL_INTERVENTIONS):
            goal = self._transition(goal, int(a))
        self._goal = goal
        self._positions = self._draw_positions()
        self._t = 0
        return self._obs(), self._info(self._matched())

    def step(self, action):
        a = int(action)
        if not 0 <= a < self.action_space.n:
            raise ValueError(f"action must be an int in [0, {self.action_space.n}); got {action!r}")
        # positions first: the number of colour draws varies with the action (descendants resampled)
        self._positions = self._draw_positions()
        self._colours = self._transition(self._colours, a)
        self._t += 1
        matched = self._matched()
        return (self._obs(), matched / self.num_objects, False, self._t >= self.episode_length,
                self._info(matched))

    def set_state(self, obs) -> None:
        """Put the env into the state `obs` (an observation vector); the episode clock is unchanged.

        For tests and data generation: positions are stored but, being noise, affect nothing.
        """
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape != self.observation_space.shape:
            raise ValueError(f"state must have shape {self.observation_space.shape}; got {obs.shape}")
        per_obj = obs.reshape(self.num_objects, 3)
        colours = per_obj[:, 0]
        if np.any(colours != np.round(colours)) or np.any(colours < 0) or np.any(colours >= self.num_colors):
            raise ValueError(f"colours must be integers in [0, {self.num_colors}); got {colours}")
        if not np.all(np.isfinite(per_obj[:, 1:])):
            raise ValueError("positions must be finite")
        self._colours = colours.astype(np.int64)
        self._positions = per_obj[:, 1:].copy()
