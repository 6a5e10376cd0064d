"""latent-ecl environments: gymnasium Envs with ground-truth factors.

    import envs
    env = envs.make("cartpole-distractor", seed=0)
    envs.list_envs()

Pixel envs return uint8 (H, W, 3) observations; state envs return float32 vectors and expose
`env.unwrapped.variables`, `env.unwrapped.action_variables` and `env.unwrapped.true_graph`.
This package knows nothing of models.
"""

from envs.errors import EnvArgumentError, EnvError, UnknownEnvError
from envs.registry import factory, list_envs, make, spec, valid_kwargs

__all__ = ["make", "factory", "list_envs", "spec", "valid_kwargs", "EnvError", "EnvArgumentError",
           "UnknownEnvError"]
