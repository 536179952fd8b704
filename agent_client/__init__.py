"""ActiveNav agent client: collection, evaluation, active learning, the launcher and the demo.

It talks to the servers only over TCP (it imports neither server package, nor torch). Importing it
registers `ActiveNav/Remote-v0`, a simulator session over TCP as a Gymnasium environment:
`gymnasium.make("agent_client:ActiveNav/Remote-v0", address="127.0.0.1:5555", task="reach_flag")`, and as a
vector of K environments in one session (one message a step):
`gymnasium.make_vec("agent_client:ActiveNav/Remote-v0", num_envs=16, vectorization_mode="vector_entry_point",
address="127.0.0.1:5555", task="reach_flag")`.
"""

from __future__ import annotations

import gymnasium as gym

if "ActiveNav/Remote-v0" not in gym.registry:
    gym.register(id="ActiveNav/Remote-v0", entry_point="agent_client.remote_env:RemoteEnv",
                 vector_entry_point="agent_client.remote_vec_env:RemoteVecEnv")  # fmt: skip


def __getattr__(name: str) -> object:
    # `from agent_client import evaluate_policy` without importing the evaluation at every `import agent_client`
    if name == "evaluate_policy":
        from agent_client.policy_eval import evaluate_policy

        return evaluate_policy
    raise AttributeError(f"module 'agent_client' has no attribute {name!r}")
