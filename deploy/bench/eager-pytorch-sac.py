#!/usr/bin/env python3
"""A plain eager PyTorch SAC update, CleanRL-style (sac_continuous_action.py), of the networks
`cargo bench -p prc-learner --features reference --bench sac_update` times: a 3 x 64 ReLU tanh-Gaussian actor and twin 3 x 64
critics, Hopper's sizes (obs 11, act 3), batch 256, one thread. One update = the critic step on the
twin-Q target, the actor step, the temperature step and the Polyak update of the target critics (what the
native update does each step). Ends with one JSON line, as every bench here does.

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch==2.13.0
    /tmp/tv/bin/python deploy/bench/eager-pytorch-sac.py
"""
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

OBS, ACT, HIDDEN, BATCH = 11, 3, 64, 256
GAMMA, TAU, LR = 0.99, 0.005, 1e-3
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def mlp(inp, out):
    return nn.Sequential(
        nn.Linear(inp, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, HIDDEN), nn.ReLU(),
        nn.Linear(HIDDEN, out),
    )


class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = mlp(OBS, 2 * ACT)

    def sample(self, obs):
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        u = mean + std * torch.randn_like(mean)
        a = torch.tanh(u)
        log_prob = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1)
        log_prob = log_prob - torch.log(1 - a.pow(2) + 1e-6).sum(-1)
        return a, log_prob


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def main():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    actor = Actor()
    q1, q2 = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)
    q1_t, q2_t = mlp(OBS + ACT, 1), mlp(OBS + ACT, 1)
    q1_t.load_state_dict(q1.state_dict())
    q2_t.load_state_dict(q2.state_dict())
    q_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=LR)
    a_opt = torch.optim.Adam(actor.parameters(), lr=LR)
    log_alpha = torch.zeros(1, requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha], lr=LR)
    target_entropy = -float(ACT)

    obs = torch.randn(BATCH, OBS)
    act = torch.rand(BATCH, ACT) * 2 - 1
    rew = torch.randn(BATCH)
    nxt = torch.randn(BATCH, OBS)
    done = torch.zeros(BATCH)

    def update():
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            na, nlp = actor.sample(nxt)
            sa = torch.cat([nxt, na], 1)
            q_next = torch.min(q1_t(sa), q2_t(sa)).view(-1) - alpha * nlp
            target = rew + (1 - done) * GAMMA * q_next
        sa = torch.cat([obs, act], 1)
        q_loss = F.mse_loss(q1(sa).view(-1), target) + F.mse_loss(q2(sa).view(-1), target)
        q_opt.zero_grad()
        q_loss.backward()
        q_opt.step()

        pa, lp = actor.sample(obs)
        spa = torch.cat([obs, pa], 1)
        actor_loss = (alpha * lp - torch.min(q1(spa), q2(spa)).view(-1)).mean()
        a_opt.zero_grad()
        actor_loss.backward()
        a_opt.step()

        alpha_loss = (-log_alpha.exp() * (lp.detach() + target_entropy)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()

        with torch.no_grad():
            for net, tgt in ((q1, q1_t), (q2, q2_t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.data.mul_(1 - TAU).add_(TAU * p.data)

    for _ in range(200):
        update()
    best = float("inf")
    for _ in range(3):
        n = 2000
        start = time.perf_counter()
        for _ in range(n):
            update()
        best = min(best, (time.perf_counter() - start) / n)
    print(f"eager PyTorch {torch.__version__} SAC update, one thread: {best * 1e3:.3f} ms (best of 3 x 2000)")
    print(json.dumps({
        "bench": "eager_pytorch_sac",
        "ms_per_update": round(best * 1e3, 4),
        "torch": torch.__version__,
        "cpu": cpu_model(),
    }))


if __name__ == "__main__":
    main()
