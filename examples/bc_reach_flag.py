"""Behaviour cloning with the `imitation` library, from ActiveNav's teacher, on ReachFlag — no glue code.

The teacher is a policy callable (`simulator_server.expert.TeacherPolicy`) that imitation's rollout
collection accepts as it is; labels survive auto-resets; `is_success` comes in the final info.

Install (imitation 1.0.1 pins gymnasium 0.29 and Stable-Baselines3 2.2, but runs on gymnasium 1.x with
SB3 ≥ 2.4: install it without its pins, beside the project):

    pip install torch==2.13.0 -e . "stable-baselines3>=2.4"
    pip install --no-deps imitation==1.0.1

Run (a few minutes on 2 CPU cores):

    python examples/bc_reach_flag.py --rounds 60 --epochs 4 --eval-rounds 30 --onnx runs/bc.onnx

With `--onnx FILE` the learnt policy is exported to ONNX (the contract of PROTOCOL.md, "ONNX files": raw uint8
frames in, logits over the env's four actions out), served by `prediction-server serve --model FILE`, and
evaluated by `agent-client evaluate` on the same seeds, the client as it is (`pip install -e ".[onnx]"`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import torch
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


class Logits(torch.nn.Module):
    """The SB3 policy as the contract wants it: frames (N, 90, 120, 3) uint8 → logits over the env's actions."""

    def __init__(self, policy: ActorCriticCnnPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        features = self.policy.extract_features(frames.permute(0, 3, 1, 2).float())  # SB3 divides images by 255
        return self.policy.action_net(self.policy.mlp_extractor.forward_actor(features))


def export_onnx(policy: ActorCriticCnnPolicy, path: str) -> None:
    """Write `policy` as an ONNX file of the contract (its actions in the env's order)."""
    import onnx

    policy.eval()
    frames = torch.zeros(2, 90, 120, 3, dtype=torch.uint8)
    program = torch.onnx.export(Logits(policy), (frames,), input_names=["frames"], output_names=["logits"],
                                dynamic_shapes={"frames": {0: torch.export.Dim("batch")}}, dynamo=True,
                                verbose=False)  # fmt: skip
    model = program.model_proto
    entry = model.metadata_props.add()
    entry.key, entry.value = "activenav.action_names", "forward,backward,turn_left,turn_right"  # Discrete(4)
    onnx.save(model, path)


def serve_and_evaluate(path: str, rounds: int) -> dict:
    """`prediction-server serve --model path`, then `agent-client evaluate` against it; its summary."""
    server = subprocess.Popen([sys.executable, "-m", "prediction_server.cli", "serve", "--model", path, "--port", "0"],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert server.stdout is not None
        address = server.stdout.readline().split()[-1]
        done = subprocess.run([sys.executable, "-m", "agent_client.cli", "evaluate", "--task", "reach_flag",
                               "--rounds", str(rounds), "--predictor", address, "--out", path + ".rounds.jsonl"],
                              capture_output=True, text=True, check=True)  # fmt: skip
        return json.loads(done.stdout.strip().splitlines()[-1])
    finally:
        server.terminate()
        server.wait(timeout=10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=60, help="teacher rounds to learn from")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--eval-rounds", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--onnx", metavar="FILE", help="also export the policy to FILE, serve it and evaluate it")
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
    if args.onnx:
        export_onnx(trainer.policy, args.onnx)
        served = serve_and_evaluate(args.onnx, args.eval_rounds)
        print(f"{args.onnx}, served and evaluated by agent-client: {served['success_rate'] * 100:.1f} % over "
              f"{served['rounds']} rounds (teacher {served['teacher_success_rate'] * 100:.1f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
