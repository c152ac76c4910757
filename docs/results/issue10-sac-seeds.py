"""Draws issue10-sac-seeds.png from issue10-sac-seeds.csv: SAC hopper-v5 evaluation returns over 200k env
steps, 12 seeds each: stop 19's learner on one thread, 20fd3e9's (the native learner before stop 19's GEMM
changes: k chunks, copied blocks of B, narrow products), stop 20's with the critics on two threads, and stop
21's `--lockstep` runs (fixed by their seed; two learner threads). Needs matplotlib (pip install matplotlib).

    python docs/results/issue10-sac-seeds.py
"""

import csv
import os
import statistics
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
# 5eab6c9 (seeds 0-5) and 8ad2ae2 (seeds 6-11) share the AVX-512 SAC arithmetic: the commits between them
# change the AVX2 kernel and build tanh with FMA, which rounds the same.
GROUPS = {
    "stop 19, 1 learner thread (5eab6c9, 8ad2ae2)": {"5eab6c9", "8ad2ae2"},
    "before stop 19 (20fd3e9)": {"20fd3e9"},
    "stop 20, 2 learner threads (d741cb3)": {"d741cb3"},
    # 4ce43cc (seeds 0-2) and e11eb59 (3-11) compute the same lockstep runs: e11eb59 changes only which
    # thread runs a critic job.
    "stop 21, --lockstep (4ce43cc, e11eb59)": {"4ce43cc-lockstep", "e11eb59-lockstep"},
}

curves = defaultdict(lambda: defaultdict(list))  # group -> seed -> [(steps, return)]
with open(os.path.join(HERE, "issue10-sac-seeds.csv")) as f:
    for row in csv.DictReader(f):
        group = next(g for g, bins in GROUPS.items() if row["binary"] in bins)
        curves[group][int(row["seed"])].append((int(row["env_steps"]), float(row["return_mean"])))

fig, ax = plt.subplots(figsize=(7.5, 4.6))
for (group, seeds), colour in zip(curves.items(), ["tab:blue", "tab:orange", "tab:green", "tab:red"]):
    for points in seeds.values():
        ax.plot(*zip(*points), color=colour, alpha=0.18, linewidth=0.8)
    steps = [s for s, _ in next(iter(seeds.values()))]
    median = [statistics.median(p[i][1] for p in seeds.values()) for i in range(len(steps))]
    best = statistics.median(max(r for _, r in p) for p in seeds.values())
    ax.plot(steps, median, color=colour, linewidth=2, label=f"{group}: median of {len(seeds)} seeds (median best {best:.0f})")
ax.set_xlabel("env steps")
ax.set_ylabel("evaluation return (10 episodes)")
ax.set_title("SAC, hopper-v5, 200k env steps, 12 seeds each")
ax.legend(fontsize=8, loc="upper left")
ax.grid(alpha=0.3)
fig.tight_layout()
fig.savefig(os.path.join(HERE, "issue10-sac-seeds.png"), dpi=110)
