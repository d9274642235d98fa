"""Stable-Baselines3's PPO on gymnasium's Pendulum-v1 with the settings of volgrasp's
`PpoParams::default()`: 4 environments x 1024 steps, minibatch 64, 10 epochs, gamma 0.9,
lambda 0.95, step size 1e-3 decaying linearly to 0, clip 0.2, global gradient-norm clip
0.5, value weight 0.5, no entropy bonus, separate 64-64 tanh networks with orthogonal
initialisation, advantages normalised. CPU only.

    python3 -m venv bench/.venv-sb3
    bench/.venv-sb3/bin/pip install stable-baselines3==2.7.0 gymnasium==1.2.2 torch==2.15.0
    /usr/bin/time -v bench/.venv-sb3/bin/python bench/ppo_sb3.py 200000 0 [THREADS]
    /usr/bin/time -v cargo bench -p volgrasp-ppo --bench pendulum -- 200000 0   # volgrasp
"""

import sys
import time

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy


def main():
    total = int(sys.argv[1]) if len(sys.argv) > 1 else 200_000
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    # One thread is torch's fastest setting for networks this small (fewer CPU seconds).
    torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 1)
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


if __name__ == "__main__":
    main()
