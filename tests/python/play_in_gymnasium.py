"""Plays a prc policy file through python/prc_policy.py: on the observations of an `evaluate --trace`
(the actions must be prc's) and in Gymnasium's own env from each traced episode's initial state (the
returns must be prc's), and replays prc's own actions there (the env alone: the same rewards). Prints one
JSON object; exits 1 when a check fails.

    python play_in_gymnasium.py POLICY TRACE.jsonl
"""

import json
import pathlib
import sys

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "python"))
import prc_policy  # noqa: E402

ACTION_TOLERANCE = 1e-5


def main(policy_path, trace_path):
    policy = prc_policy.load(policy_path)
    episodes = [json.loads(line) for line in open(trace_path)]
    action_diff = max(
        float(np.max(np.abs(policy.act(np.array(o, dtype=np.float32)) - np.array(a))))
        for e in episodes
        for o, a in zip(e["obs"], e["actions"])
    )
    env = gym.make({"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}[
        policy.env.split("-")[0]
    ])
    played = []
    for e in episodes:
        env.reset(seed=0)
        env.unwrapped.set_state(np.array(e["qpos"]), np.array(e["qvel"]))
        obs = env.unwrapped._get_obs()
        first_obs_diff = float(np.max(np.abs(obs.astype(np.float32) - np.array(e["obs"][0], dtype=np.float32))))
        ret, length, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy.act(obs.astype(np.float32)))
            ret, length, done = ret + reward, length + 1, terminated or truncated
            # prc's TimeLimit: the trace's episode length is the cap when it was not terminated.
            done = done or length >= 1000
        # The env alone: prc's own actions from the same state give prc's rewards.
        env.reset(seed=0)
        env.unwrapped.set_state(np.array(e["qpos"]), np.array(e["qvel"]))
        replayed = sum(env.step(np.array(a))[1] for a in e["actions"])
        played.append({
            "prc_return": sum(e["rewards"]),
            "gymnasium_return_of_prc_actions": replayed,
            "gymnasium_return": ret,
            "prc_length": len(e["rewards"]),
            "gymnasium_length": length,
            "first_obs_diff": first_obs_diff,
        })
    out = {"kind": policy.kind, "max_action_diff": action_diff, "episodes": played}
    print(json.dumps(out))
    ok = action_diff <= ACTION_TOLERANCE and all(
        p["prc_length"] == p["gymnasium_length"]
        and abs(p["prc_return"] - p["gymnasium_return"]) <= 1e-6 * max(1.0, abs(p["prc_return"]))
        and p["first_obs_diff"] <= 1e-6
        and abs(p["prc_return"] - p["gymnasium_return_of_prc_actions"]) <= 1e-9 * max(1.0, abs(p["prc_return"]))
        for p in played
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
