"""The agent registry: every agent, its family, its builder, its config sections and its layer.

An agent name may exist for both families: `ecl` on a state env is ECL on the env's variables
(`agents/state.py`), on a pixel env ECL on the world model's latents (`agents/latent.py`).

    spec = resolve("ecl", "pixels")
    cfg = spec.config(env_id, preset, overrides, seed=0)
    agent = spec.build(cfg, env, device)

Builders take (cfg, a constructed env, device): the env tells them the observation and action
spaces and, for state envs, the variables. This module never imports an env.
"""

from __future__ import annotations

import difflib
import importlib
from dataclasses import dataclass, field
from typing import Any

from latent_ecl.errors import ConfigError
from latent_ecl.runtime.config import FAMILIES, Config, config_dict, load_config

STATE_SECTIONS = ("dynamics", "mask", "reward", "planner", "pipeline")
PIXEL_SECTIONS = ("model", "actor_critic", "train")
LATENT_ECL_SECTIONS = PIXEL_SECTIONS + STATE_SECTIONS + ("latent",)
STATE_CHECKS = ("graph",)
PIXEL_CHECKS = ("identifiability",)


@dataclass(frozen=True)
class AgentSpec:
    name: str
    family: str  # "state" | "pixels"
    builder: str  # "module:callable", called as (cfg, env, device) -> agent
    sections: tuple[str, ...]
    layer: dict[str, Any] = field(default_factory=dict)  # applied first, presets refine it
    preset_sections: tuple[str, ...] = ()  # the preset files' `agents: {...}` entries it reads
    checks: tuple[str, ...] = ()  # evaluation checks of eval.json beyond returns (eval/evaluate.py)
    doc: str = ""

    def config(self, env_id: str, preset: str, overrides: list[str] = (), seed: int | None = None,
               steps: int | None = None) -> Config:
        return load_config(self.name, self.family, self.sections, self.layer,
                           self.preset_sections or (self.name,), env_id, preset, overrides, seed, steps)

    def config_dict(self, cfg: Config) -> dict[str, Any]:
        return config_dict(cfg, self.sections)

    def build(self, cfg: Config, env, device):
        module, name = self.builder.split(":")
        return getattr(importlib.import_module(module), name)(cfg, env, device)


_NO_ECL = {"step2": False, "collection": "random", "shaping": "none"}  # CDL / REG / dense baselines

# dreamer: one block that sees everything, DreamerV3 recipe, no information terms.
_DREAMER = {"model": {"layout": "dreamer",
                      "info": {"action_max": False, "action_min": False, "reward_min": False,
                               "irrelevant_recon": False}}}
# ifactor: four blocks ar/an/nr/nn and IFactor's information terms (the minimality decoder, off by
# default, is a switch). As in
# Denoised MDP, the reward-irrelevant blocks pay a smaller KL weight (nn the smallest), so content
# the reward does not need is cheaper to keep in an/nn than in ar/nr. The controllable
# reward-relevant block gets DreamerV3's 1 free nat, the others 0.25: with 0 they collapsed onto
# their priors early and the model stalled at the mean image (world model alone on random
# cartpole-distractor data, 32x32: image loss 10.4 after 3000 updates, vs 4.2-4.5 with 0.25). The
# adversarial reward term runs at scale 1 (it was 5 in the stalled run). The minimality decoder
# decodes a random quarter of the frames: the same mean loss at a quarter of the cost.
# The objective corrected as measured on blocks-synthetic (docs/results/blocks-synthetic, tests in
# tests/test_block_objective.py):
# - the action enters the controllable blocks' prior heads, not their GRU memory: through the GRU the
#   posterior of ar and an can copy a_{t-1} at no KL cost and meet the controllability term so;
# - the adversaries train only the block they push (`adversary_scope: local`): with every block's
#   inputs attached, the reward adversary on an and nn pushed ar and nr to be reward-uninformative;
# - the controllability term over ar and an jointly, so one copy is not paid twice;
# - no an+nn-only decoder (TIA's minimality term, not IFactor's): it pulls the agent's body out of ar;
# - nr's KL weight 0.5 (was 1), as in every run of that ablation.
# The KL price stays at its default: a nat of ar's representation KL costs kl_image_coef (1) x kl_rep
# (0.1) = 0.1 units of squared error (Denoised MDP charges 2). On blocks-synthetic 0.5 held no block
# better than 0.1 (own R² 0.80-0.88 either way) and left larger off-block gains (0.30-0.75 against
# 0.22-0.66); on cartpole-distractor's frames it left the tiny world model's held-out image loss at
# 9.3 after 1000 updates (0.1: 7.4; the mean frame: 10.7).
_IFACTOR = {"model": {
    "layout": "ifactor", "strict": False, "action_input": "prior_head",
    "block_kl_scale": {"ar": 1.0, "nr": 0.5, "an": 0.5, "nn": 0.25},
    "block_free_nats": {"ar": 1.0, "nr": 0.25, "an": 0.25, "nn": 0.25},
    "info": {"action_max": True, "action_min": True, "reward_min": True, "irrelevant_recon": False,
             "action_max_mode": "joint", "adversary_scope": "local",
             "action_min_estimator": "adversarial", "reward_min_estimator": "adversarial",
             "action_max_scale": 1.0, "action_min_scale": 1.0, "reward_min_scale": 1.0,
             "irrelevant_recon_scale": 0.5, "irrelevant_recon_fraction": 0.25}}}



def _state(name: str, layer: dict, doc: str) -> AgentSpec:
    return AgentSpec(name, "state", "latent_ecl.agents.state:build", STATE_SECTIONS, layer,
                     checks=STATE_CHECKS, doc=doc)


def _pixels(name: str, layer: dict, doc: str) -> AgentSpec:
    return AgentSpec(name, "pixels", "latent_ecl.agents.pixel:build", PIXEL_SECTIONS, layer,
                     checks=PIXEL_CHECKS, doc=doc)


# ecl on pixels: IFactor's world model and task actor-critic, ECL on its latents (agents/latent.py).
# Step 1 collects with the task policy; the ECL model keeps learning after Step 2 because the
# world model (the meaning of the latents) does. Sizes are for ~50 latent variables (32 categorical
# slots + the GRU states at the cpu size) and were measured (scripts/bench.py, ecl_scaling):
# - each block's GRU state is cut into variables of 16 values (`latent.h_chunk`), the z slots'
#   class count: all variables share one padded width P, and one 64-value h made P = 64 for the
#   16-class slots too (the CMI pass took 0.60 s against 0.21 s, the bonus 0.17 s against 0.08 s);
# - one-step model loss, feature width 16, batch 64, one ECL update every second world-model
#   update: the two-step loss at width 32 and batch 256 cost 0.96 s an update, 4x the world model's;
# - the bonus reaches the actor as a reward the critic learns (`latent.bonus_grad`): the dynamics
#   gradient through ECL's model tripled the actor-critic update;
# - the masked mode also drops the action, and continuous variables have a std floor of e^-1: the
#   GRU states are deterministic, and without both their CMIs had spurious action and cross-block
#   edges on a planted latent process (tests/test_latent_ecl.py).
_LATENT_ECL = {**_IFACTOR,
               "latent": {"h_chunk": 16, "ecl_ratio": 0.5},
               "dynamics": {"feature_dims": [16], "head_dims": [32], "batch_size": 64, "lr": 1e-3,
                            "pred_steps": 1, "drop_action": True, "logstd_min": -1.0},
               "mask": {"threshold": 0.02, "ema": 0.99, "every": 10, "batch": 128},
               "reward": {"hidden": [64], "batch_size": 128},
               "pipeline": {"collection": "task", "step3_train_model": True},
               "planner": {"candidates": 64, "iterations": 5, "top": 8, "horizon": 12, "action_noise": 0.0}}


def _latent(name: str, mask: str, doc: str) -> AgentSpec:
    return AgentSpec(name, "pixels", "latent_ecl.agents.latent:build", LATENT_ECL_SECTIONS,
                     {**_LATENT_ECL, "mask": {**_LATENT_ECL["mask"], "kind": mask}},
                     preset_sections=("ifactor", "ecl"), checks=PIXEL_CHECKS + ("graph_blocks",), doc=doc)


_SPECS = [
    # state envs: the identity encoder; CDL and REG are the ECL pipeline without Step 2 and without
    # the curiosity bonus; MLP and GNN replace the factored model by a dense one. All share the
    # planner and the budgets.
    _state("ecl", {"mask": {"kind": "con"}},
           "ECL-Con: CMI mask, empowerment-gap exploration, curiosity-shaped CEM"),
    _state("ecl-con", {"mask": {"kind": "con"}}, "ECL with the constraint-based (CMI) mask (= ecl)"),
    _state("ecl-sco", {"mask": {"kind": "sco"}}, "ECL with the score-based (sparsity-penalised) mask"),
    _state("ecl-cit", {"mask": {"kind": "cit"}}, "ECL with causal-learn conditional-independence tests"),
    _state("cdl", {"mask": {"kind": "con"}, "pipeline": _NO_ECL},
           "CDL: CMI mask, random collection, no shaping"),
    _state("reg", {"mask": {"kind": "sco"}, "pipeline": _NO_ECL},
           "REG: score-based mask, no Step 2, no shaping"),
    _state("mlp", {"dynamics": {"kind": "mlp"}, "mask": {"kind": "none"}, "pipeline": _NO_ECL},
           "monolithic dense MLP dynamics"),
    _state("gnn", {"dynamics": {"kind": "gnn"}, "mask": {"kind": "none"}, "pipeline": _NO_ECL},
           "dense message-passing GNN dynamics"),
    # pixel envs
    _pixels("dreamer", _DREAMER, "DreamerV3-style: one latent block, imagination actor-critic"),
    _pixels("ifactor", _IFACTOR, "IFactor: four latent blocks ar/an/nr/nn with the information terms"),
    _latent("ecl", "con", "ECL-Con on IFactor's latents: latent mask, empowerment-gap pi_e, curiosity"),
    _latent("ecl-con", "con", "ECL on IFactor's latents with the CMI mask (= ecl)"),
    _latent("ecl-sco", "sco", "ECL on IFactor's latents with the score-based mask"),
]
REGISTRY: dict[tuple[str, str], AgentSpec] = {(s.name, s.family): s for s in _SPECS}


def agents(family: str | None = None) -> list[str]:
    """Agent names, in registry order (of one family, or of any)."""
    names = [s.name for s in _SPECS if family is None or s.family == family]
    return list(dict.fromkeys(names))


def resolve(agent: str, family: str) -> AgentSpec:
    """The spec of `agent` on `family` envs, or a ConfigError naming the valid choices."""
    if family not in FAMILIES:
        raise ConfigError(f"unknown env family {family!r}; valid: {', '.join(FAMILIES)}")
    if (agent, family) in REGISTRY:
        return REGISTRY[(agent, family)]
    everywhere = agents()
    if agent not in everywhere:
        close = difflib.get_close_matches(agent, everywhere, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"unknown agent {agent!r}.{hint} Valid agents: {', '.join(everywhere)}")
    other = [f for f in FAMILIES if (agent, f) in REGISTRY]
    kind = "a pixel env" if family == "pixels" else "a state env"
    raise ConfigError(f"agent {agent!r} runs on {' and '.join(other)} envs, not on {kind}. "
                      f"Agents for {family} envs: {', '.join(agents(family))}")
