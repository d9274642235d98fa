"""Stable-Baselines3's PPO on gymnasium's Pendulum-v1 with the settings of volgrasp's
`PpoParams::default()`: 4 environments x 1024 steps, minibatch 64, 10 epochs, gamma 0.9,
lambda 0.95, step size 1e-3 decaying linearly to 0, clip 0.2, global gradient-norm clip
0.5, value weight 0.5, no entropy bonus, separate 64-64 tanh networks with orthogonal
initialisation, advantages normalised. CPU only.

    python3 -m venv bench/.venv-sb3
    bench/.venv-sb3/bin/pip install stable-baselines3==2.7.0 gymnasium==1.2.2 torch==2.15.0
    /usr/bin/time -v cargo bench -p volgrasp-ppo --bench pendulum -- 200000 0 --policy=/tmp/p.json
    /usr/bin/time -v bench/.venv-sb3/bin/python bench/ppo_sb3.py 200000 0 [THREADS] [--volgrasp-policy=/tmp/p.json]

With --volgrasp-policy, both trained policies are also scored deterministically on the
same 100 gymnasium episodes (seeds 1000..1099), so their returns are measured on the same
starts (each tool's own evaluation starts from other states).
"""

import json
import sys
import time

import gymnasium
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy


def volgrasp_policy(path):
    """The mean action of a policy written by the Rust bench: 3 -> 64 -> 64 -> 1, tanh, x @ W + b."""
    weights = np.array(json.load(open(path)), dtype=np.float32)
    layers, at = [], 0
    for fan_in, fan_out in [(3, 64), (64, 64), (64, 1)]:
        w = weights[at : at + fan_in * fan_out].reshape(fan_in, fan_out)
        at += fan_in * fan_out
        b = weights[at : at + fan_out]
        at += fan_out
        layers.append((w, b))

    def act(obs):
        h = np.asarray(obs, dtype=np.float32)
        for i, (w, b) in enumerate(layers):
            h = h @ w + b
            if i < 2:
                h = np.tanh(h)
        return h

    return act


def same_episodes(act, episodes=100):
    """Mean return of a deterministic policy over gymnasium episodes seeded 1000, 1001, ..."""
    env = gymnasium.make("Pendulum-v1")
    total = 0.0
    for i in range(episodes):
        obs, _ = env.reset(seed=1000 + i)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.clip(act(obs), -2.0, 2.0))
            total += reward
            done = terminated or truncated
    return total / episodes


def main():
    flags = [a for a in sys.argv[1:] if a.startswith("--")]
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    total = int(args[0]) if len(args) > 0 else 200_000
    seed = int(args[1]) if len(args) > 1 else 0
    # One thread is torch's fastest setting for networks this small (fewer CPU seconds).
    torch.set_num_threads(int(args[2]) if len(args) > 2 else 1)
    env = make_vec_env("Pendulum-v1", n_envs=4, seed=seed)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=1024,
        batch_size=64,
        n_epochs=10,
        gamma=0.9,
        gae_lambda=0.95,
        learning_rate=lambda left: 1e-3 * left,
        clip_range=0.2,
        max_grad_norm=0.5,
        vf_coef=0.5,
        ent_coef=0.0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh, ortho_init=True),
        seed=seed,
        device="cpu",
        verbose=0,
    )
    started, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=total)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu
    steps = model.num_timesteps
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=1000)
    mean, _ = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    print(
        f"SB3 {__import__('stable_baselines3').__version__} PPO (torch {torch.__version__}, {torch.get_num_threads()} threads): "
        f"{steps} steps in {wall:.1f} s ({cpu:.1f} CPU s): {1e6 * cpu / steps:.1f} CPU-µs per environment step; "
        f"final return {mean:.1f}"
    )
    for flag in flags:
        if flag.startswith("--volgrasp-policy="):
            sb3 = same_episodes(lambda obs: model.predict(obs, deterministic=True)[0])
            ours = same_episodes(volgrasp_policy(flag.split("=", 1)[1]))
            print(f"on the same 100 episodes (seeds 1000..1099): SB3 {sb3:.1f}, volgrasp {ours:.1f}")


if __name__ == "__main__":
    main()
