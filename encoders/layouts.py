"""Block layouts of the block RSSM: which blocks exist and how they connect.

A layout is a tuple of `Block`s. Sizes given to `make_layout` are TOTALS over all blocks, so a
`dreamer` model and an `ifactor` model built from the same numbers have equal total latent size.

- `dreamer`: one block `all` that sees everything (DreamerV3 baseline).
- `ifactor`: four blocks; x_{t-1} lists the parents of the block's prior at t:
    ar: (ar, nr) + a_{t-1}    reward, decoder, actor/critic
    nr: (ar, nr)              reward, decoder, actor/critic
    an: (all)    + a_{t-1}    decoder only
    nn: (all)                 decoder only
  `strict=True`: uncontrollable blocks have no controllable parents (nr: (nr); nn: (nr, nn)),
  so no path carries an action into nr or nn at any horizon.
- `diagonal`: the same four blocks, each prior reading only its own block (ar: (ar) + a_{t-1},
  an: (an) + a_{t-1}, nr: (nr), nn: (nn)). This is Denoised MDP's structure and the true graph of
  distractor Cartpole. A block's GRU reads its parents' z and h, and h pays no KL or information
  term, so under `ifactor` nr can copy ar's state for free, and an and nn every block's; with no
  cross-block parents that path is closed.

`action_input` says where a_{t-1} enters every controllable block (ar and an; dreamer's one block):
- `gru`: the GRU input. The GRU state h^k, which each posterior reads and which pays no KL, then
  holds a copy of a_{t-1}, so a controllability term on z^k is met by copying the action, not by
  reading its effect in the frame.
- `prior_head`: the prior head (the MLP after the GRU) instead. No GRU state holds a copy of
  a_{t-1}; the action still shapes each prior's z, and through z every later step. The world
  model then gives a_{t-1} to the reward and continue heads explicitly, because the reward's
  control cost would otherwise make ar store it.
"""

from __future__ import annotations

from dataclasses import dataclass

LAYOUTS = ("dreamer", "ifactor", "diagonal")
ACTION_INPUTS = ("gru", "prior_head")
IFACTOR_BLOCKS = ("ar", "an", "nr", "nn")


@dataclass(frozen=True)
class Block:
    name: str
    parents: tuple[str, ...]  # blocks whose state at t-1 feeds this block's prior at t (incl. itself)
    sees_action: bool  # a_{t-1} enters the prior: the block is (meant to be) controllable
    reward_relevant: bool  # feeds the reward/continue heads and the actor-critic
    deter: int  # GRU state size
    stoch: int  # number of stochastic variables (each `classes`-way, or one Gaussian dim)
    hidden: int  # width of the block's input/prior/posterior layers
    action_in_head: bool = False  # a_{t-1} enters the prior head, not the GRU (needs sees_action)


def _split(total: int, weights: list[float], what: str) -> list[int]:
    """Integer split of `total` proportional to `weights`, summing to `total`, each >= 1."""
    raw = [total * w / sum(weights) for w in weights]
    sizes = [max(1, int(r)) for r in raw]
    order = sorted(range(len(raw)), key=lambda i: raw[i] - int(raw[i]), reverse=True)
    i = 0
    while sum(sizes) < total:
        sizes[order[i % len(order)]] += 1
        i += 1
    if sum(sizes) != total:
        raise ValueError(f"cannot split {what}={total} over {len(weights)} blocks")
    return sizes


def make_layout(name: str, deter: int, stoch: int, hidden: int, strict: bool = False,
                block_weights: dict[str, float] | None = None,
                action_input: str = "gru", parents: dict[str, list[str]] | None = None) -> tuple[Block, ...]:
    """Blocks of layout `name` with total sizes split by `block_weights` (default equal); `parents`
    replaces the parent sets of the blocks it names (each a list of block names)."""
    if name not in LAYOUTS:
        raise ValueError(f"unknown layout {name!r}; valid layouts: {', '.join(LAYOUTS)}")
    if action_input not in ACTION_INPUTS:
        raise ValueError(f"unknown action_input {action_input!r}; valid: {', '.join(ACTION_INPUTS)}")
    in_head = action_input == "prior_head"
    if name == "dreamer":
        if parents:
            raise ValueError("block_parents apply to multi-block layouts; 'dreamer' has one block")
        if block_weights:
            raise ValueError("block_weights apply to multi-block layouts; 'dreamer' has one block")
        return (Block("all", ("all",), True, True, deter, stoch, hidden, action_in_head=in_head),)
    if strict and name == "diagonal":
        raise ValueError("strict applies to the 'ifactor' layout; 'diagonal' has no cross-block parents")
    weights = dict.fromkeys(IFACTOR_BLOCKS, 1.0)
    for key, value in (block_weights or {}).items():
        if key not in weights:
            raise ValueError(f"block_weights: unknown block {key!r}; blocks: {', '.join(IFACTOR_BLOCKS)}")
        weights[key] = float(value)
    w = [weights[b] for b in IFACTOR_BLOCKS]
    split = zip(_split(deter, w, "deter"), _split(stoch, w, "stoch"), _split(hidden, w, "hidden"))
    sizes = {b: dict(zip(("deter", "stoch", "hidden"), s)) for b, s in zip(IFACTOR_BLOCKS, split)}
    everything = IFACTOR_BLOCKS
    overrides, parents = parents, {"ar": ("ar", "nr"), "nr": ("ar", "nr"), "an": everything, "nn": everything}
    if strict:
        parents.update(nr=("nr",), nn=("nr", "nn"))
    if name == "diagonal":
        parents = {b: (b,) for b in IFACTOR_BLOCKS}
    for block, chosen in (overrides or {}).items():
        if block not in parents:
            raise ValueError(f"block_parents: unknown block {block!r}; blocks: {', '.join(IFACTOR_BLOCKS)}")
        unknown = [p for p in chosen if p not in IFACTOR_BLOCKS]
        if unknown:
            raise ValueError(f"block_parents.{block}: unknown block(s) {unknown}; blocks: "
                             f"{', '.join(IFACTOR_BLOCKS)}")
        parents[block] = tuple(b for b in IFACTOR_BLOCKS if b in chosen)
    sees_action = {"ar": True, "an": True, "nr": False, "nn": False}
    reward = {"ar": True, "nr": True, "an": False, "nn": False}
    return tuple(Block(b, parents[b], sees_action[b], reward[b], **sizes[b],
                       action_in_head=in_head and sees_action[b]) for b in IFACTOR_BLOCKS)


def closure(blocks: tuple[Block, ...], names: tuple[str, ...]) -> tuple[str, ...]:
    """`names` plus every ancestor through prior parents, in layout order."""
    by_name = {b.name: b for b in blocks}
    need, todo = set(names), list(names)
    while todo:
        for p in by_name[todo.pop()].parents:
            if p not in need:
                need.add(p)
                todo.append(p)
    return tuple(b.name for b in blocks if b.name in need)
