#!/usr/bin/env python3
"""A dataset made by a peer library, for issue 29: a Stable-Baselines3 policy (SB3's defaults) trained on a
Gymnasium v5 MuJoCo env until a 5-episode evaluation with sampled actions reaches a target return, then
N transitions recorded with sampled actions, written in D4RL's HDF5 layout (observations, actions,
rewards, terminals, timeouts, next_observations, infos/qpos, infos/qvel).

    python3 record_sb3.py --env Hopper-v5 --algo ppo --target 1100 --transitions 100000 --seed 0 \
        --out hopper-sb3-ppo.hdf5      (needs stable-baselines3, gymnasium[mujoco], h5py)

The training log (steps, evaluation return) and the recorded data's return are printed, and written to
OUT.json beside the file.
"""
import argparse
import json
import time

import gymnasium as gym
import h5py
import numpy as np


def evaluate(model, env_id, seed, episodes=5):
    env = gym.make(env_id)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + 1000 + ep)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def record(model, env_id, seed, n):
    env = gym.make(env_id)
    cols = {k: [] for k in ["observations", "actions", "rewards", "terminals", "timeouts",
                            "next_observations", "qpos", "qvel"]}
    returns, total = [], 0.0
    obs, _ = env.reset(seed=seed)
    for _ in range(n):
        data = env.unwrapped.data
        qpos, qvel = data.qpos.copy(), data.qvel.copy()
        action, _ = model.predict(obs, deterministic=False)
        action = np.clip(action, env.action_space.low, env.action_space.high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k, v in [("observations", obs), ("actions", action), ("rewards", reward),
                     ("terminals", terminated), ("timeouts", truncated),
                     ("next_observations", next_obs), ("qpos", qpos), ("qvel", qvel)]:
            cols[k].append(v)
        total += reward
        obs = next_obs
        if terminated or truncated:
            returns.append(total)
            total = 0.0
            obs, _ = env.reset()
    # The last, unfinished episode ends the file as a timeout, as D4RL's files do.
    cols["timeouts"][-1] = not cols["terminals"][-1]
    return cols, returns


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", required=True)
    p.add_argument("--algo", choices=["ppo", "sac"], required=True)
    p.add_argument("--target", type=float, required=True)
    p.add_argument("--transitions", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, default=8192, help="env steps between evaluations")
    p.add_argument("--max-steps", type=int, default=2_000_000)
    p.add_argument("--out", required=True)
    a = p.parse_args()

    import torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(1)
    algo = PPO if a.algo == "ppo" else SAC
    model = algo("MlpPolicy", a.env, seed=a.seed, verbose=0)
    log, steps, started = [], 0, time.time()
    while True:
        model.learn(a.chunk, reset_num_timesteps=False)
        steps = model.num_timesteps
        ret = evaluate(model, a.env, a.seed)
        log.append({"env_steps": steps, "eval_return_sampled": ret})
        print(f"{steps} steps: evaluation return {ret:.1f} ({time.time() - started:.0f} s)", flush=True)
        if ret >= a.target or steps >= a.max_steps:
            break
    cols, returns = record(model, a.env, a.seed, a.transitions)
    with h5py.File(a.out, "w") as f:
        f["observations"] = np.asarray(cols["observations"], dtype=np.float32)
        f["actions"] = np.asarray(cols["actions"], dtype=np.float32)
        f["rewards"] = np.asarray(cols["rewards"], dtype=np.float32)
        f["terminals"] = np.asarray(cols["terminals"], dtype=bool)
        f["timeouts"] = np.asarray(cols["timeouts"], dtype=bool)
        f["next_observations"] = np.asarray(cols["next_observations"], dtype=np.float32)
        f["infos/qpos"] = np.asarray(cols["qpos"], dtype=np.float64)
        f["infos/qvel"] = np.asarray(cols["qvel"], dtype=np.float64)
    summary = {
        "env": a.env, "algo": a.algo, "seed": a.seed, "target": a.target,
        "trained_env_steps": steps, "training_log": log,
        "transitions": a.transitions, "episodes": len(returns),
        "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
        "train_seconds": time.time() - started,
    }
    with open(a.out + ".json", "w") as f:
        json.dump(summary, f, indent=1)
    print(f"{a.out}: {a.transitions} transitions, {len(returns)} episodes, "
          f"return {summary['return_mean']:.1f} ± {summary['return_std']:.1f}")


if __name__ == "__main__":
    main()
