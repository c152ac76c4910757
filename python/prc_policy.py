"""Play a prc policy file with numpy alone (torch optional): the layout is docs/policy-files.md.

    from prc_policy import load
    policy = load("runs/main/hopper-v5/prc/policy-best.safetensors")
    action = policy.act(obs)                          # the executed action, as `prc-learner evaluate` plays it
    action = policy.act(obs, deterministic=False, rng=np.random.default_rng(0))

Reads every kind prc writes: sac-policy, ppo-policy, prc-policy (an agent of either kind and the clone it
acts around), bc-deterministic, bc-gaussian, bc-tanh-gaussian and offline-policy. Needs `numpy` and
`safetensors` from PyPI. Arithmetic is float32, as prc's own; actions agree with prc's to about 1e-6.
"""

import json

import numpy as np
from safetensors import safe_open

FORMAT_VERSION = 1
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Mlp:
    """An MLP in PyTorch's nn.Linear layout: `{prefix}l{i}.weight` [out, in], `{prefix}l{i}.bias` [out]."""

    def __init__(self, tensors, prefix, spec):
        sizes = [spec["input"], *spec["hidden"], spec["output"]]
        self.layers = []
        for i in range(len(sizes) - 1):
            w = tensors[f"{prefix}l{i}.weight"].astype(np.float32)
            b = tensors[f"{prefix}l{i}.bias"].astype(np.float32)
            if w.shape != (sizes[i + 1], sizes[i]) or b.shape != (sizes[i + 1],):
                raise ValueError(f"{prefix}l{i}: shape {w.shape}, expected {(sizes[i + 1], sizes[i])}")
            self.layers.append((w, b))
        self.hidden = {"relu": lambda x: np.maximum(x, 0), "tanh": np.tanh}[spec["hidden_activation"]]
        self.output = {"linear": lambda x: x, "tanh": np.tanh}[spec["output_activation"]]

    def __call__(self, x):
        x = np.asarray(x, dtype=np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            x = self.hidden(x) if i + 1 < len(self.layers) else self.output(x)
        return x


class Agent:
    """A SAC (tanh-Gaussian) or PPO (Gaussian, normalised observations) actor on the box [-scale, scale]."""

    def __init__(self, tensors, meta, kind, prefix):
        self.kind = kind
        self.scale = np.float32(meta.get("prc.scale", "1"))
        self.net = Mlp(tensors, prefix, json.loads(meta["prc.spec"]))
        if kind == "ppo-policy":
            self.log_std = tensors[f"{prefix}log_std"].astype(np.float32)
            self.obs_mean = tensors[f"{prefix}obs_mean"].astype(np.float32)
            self.obs_scale = tensors[f"{prefix}obs_scale"].astype(np.float32)
            self.obs_clip = np.float32(float(meta["prc.obs_clip"]))
        elif kind != "sac-policy":
            raise ValueError(f"agent kind {kind}")

    def act(self, obs, deterministic, rng):
        obs = np.asarray(obs, dtype=np.float32)
        if self.kind == "sac-policy":
            out = self.net(obs)
            n = out.shape[-1] // 2
            mean, log_std = out[..., :n], np.clip(out[..., n:], LOG_STD_MIN, LOG_STD_MAX)
            u = mean if deterministic else mean + np.exp(log_std) * rng.standard_normal(mean.shape, dtype=np.float32)
            return self.scale * np.tanh(u)
        x = np.clip((obs - self.obs_mean) * self.obs_scale, -self.obs_clip, self.obs_clip)
        mean = self.net(x)
        a = mean if deterministic else mean + np.exp(self.log_std) * rng.standard_normal(mean.shape, dtype=np.float32)
        return np.clip(a, -self.scale, self.scale)


class Policy:
    """What a file plays: `act(obs)` returns the action the env executes, in [-1, 1]^act_dim (float64)."""

    def __init__(self, path):
        with safe_open(path, framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        self.path, self.meta = path, meta
        self.kind = meta.get("prc.kind")
        version = int(meta.get("prc.format_version", FORMAT_VERSION))
        if version != FORMAT_VERSION:
            raise ValueError(f"{path}: policy format version {version}; this loader reads {FORMAT_VERSION}")
        self.env = meta.get("prc.env")
        self.obs_dim, self.act_dim = int(meta["prc.obs_dim"]), int(meta["prc.act_dim"])
        self.info = {k[len("prc.info."):]: v for k, v in meta.items() if k.startswith("prc.info.")}
        self.agent, self.clone, self.gaussian_mean = None, None, None
        if self.kind in ("sac-policy", "ppo-policy"):
            self.agent = Agent(tensors, meta, self.kind, "")
        elif self.kind == "prc-policy":
            self.agent = Agent(tensors, meta, meta["prc.agent_kind"], "agent.")
            self.clone = Mlp(tensors, "clone.", json.loads(meta["prc.clone_spec"]))
        elif self.kind in ("bc-deterministic", "offline-policy"):
            self.clone = Mlp(tensors, "", json.loads(meta["prc.spec"]))
        elif self.kind in ("bc-gaussian", "bc-tanh-gaussian"):
            # Played as a SAC actor on the whole box: tanh of the mean head.
            self.agent = Agent(tensors, {**meta, "prc.scale": "1"}, "sac-policy", "")
        else:
            raise ValueError(f"{path}: holds a {self.kind}, not a policy")

    def act(self, obs, deterministic=True, rng=None):
        """The executed action at `obs` (one observation, or a batch as rows)."""
        if not deterministic and rng is None:
            rng = np.random.default_rng()
        obs = np.asarray(obs, dtype=np.float32)
        a = None if self.agent is None else self.agent.act(obs, deterministic, rng)
        if self.clone is not None:
            base = self.clone(obs)
            a = base if a is None else base + a
        return np.clip(a, -1.0, 1.0).astype(np.float64)


def load(path):
    return Policy(path)
