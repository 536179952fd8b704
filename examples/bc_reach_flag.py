"""Behaviour cloning with the `imitation` library, from ActiveNav's teacher, on ReachFlag — no glue code.

The teacher is a policy callable (`simulator_server.expert.TeacherPolicy`) that imitation's rollout
collection accepts as it is; labels survive auto-resets; `is_success` comes in the final info.

Install (imitation 1.0.1 pins gymnasium 0.29 and Stable-Baselines3 2.2, but runs on gymnasium 1.x with
SB3 ≥ 2.4: install it without its pins, beside the project):

    pip install torch==2.13.0 -e . "stable-baselines3>=2.4"
    pip install --no-deps imitation==1.0.1

Run (a few minutes on 2 CPU cores):

    python examples/bc_reach_flag.py --rounds 60 --epochs 4 --eval-rounds 30
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
from imitation.algorithms import bc
from imitation.data import rollout
from imitation.data.wrappers import RolloutInfoWrapper
from stable_baselines3.common.policies import ActorCriticCnnPolicy
from stable_baselines3.common.vec_env import DummyVecEnv, VecTransposeImage

import simulator_server  # noqa: F401 - registers the ActiveNav environments
from simulator_server.expert import TeacherPolicy


def make_venv(n: int, seed: int) -> VecTransposeImage:
    """n ReachFlag envs, channels first (what SB3's CNN policies take); seeded."""
    venv = DummyVecEnv([lambda: RolloutInfoWrapper(gym.make("ActiveNav/ReachFlag-v1")) for _ in range(n)])
    venv.seed(seed)
    return VecTransposeImage(venv)


def success_rate(policy: object, rounds: int, seed: int) -> float:
    """The fraction of `rounds` rounds (seeds from `seed`) in which `policy` reaches the flag."""
    env = gym.make("ActiveNav/ReachFlag-v1")
    wins = 0
    for r in range(rounds):
        obs, _ = env.reset(seed=seed + r)
        while True:
            action, _ = policy.predict(np.transpose(obs, (2, 0, 1)), deterministic=True)
            obs, _, terminated, truncated, info = env.step(int(action))
            if terminated or truncated:
                wins += bool(info.get("is_success"))
                break
    return wins / rounds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=60, help="teacher rounds to learn from")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--eval-rounds", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    venv = make_venv(4, args.seed)
    trajectories = rollout.rollout(
        TeacherPolicy(venv), venv, rollout.make_sample_until(min_episodes=args.rounds), rng=rng, unwrap=False
    )
    transitions = rollout.flatten_trajectories(trajectories)
    print(f"{len(trajectories)} teacher rounds, {len(transitions)} frames")
    trainer = bc.BC(
        observation_space=venv.observation_space,
        action_space=venv.action_space,
        demonstrations=transitions,
        policy=ActorCriticCnnPolicy(venv.observation_space, venv.action_space, lambda _: 1e-3),
        rng=rng,
    )
    trainer.train(n_epochs=args.epochs, progress_bar=True)
    rate = success_rate(trainer.policy, args.eval_rounds, seed=1_000_000)
    print(f"BC success over {args.eval_rounds} rounds (seeds 1,000,000+): {rate * 100:.1f} %")


if __name__ == "__main__":
    main()
