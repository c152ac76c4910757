#!/usr/bin/env python3
"""Issue 29's summary of PRC runs: per variant, the mean over seeds of each evaluation step (with the
seeds' min-max band) in a figure, and a table of BC (the step-0 evaluation), the mean, the lowest and
the best evaluation after the warm-up (from the first one that follows an update), the final one, the
mean of the last five, the one the run's own reward (û) ranks highest, and the lowest mean over the
seeds at one evaluation step after the warm-up. Scores are D4RL normalised
(eval.csv's `score`).

    python3 curves.py OUT.png VARIANT=RUN_DIR[,RUN_DIR...] ...   (needs matplotlib)
"""
import csv
import statistics
import sys


def read(run_dir):
    with open(f"{run_dir}/eval.csv") as f:
        rows = list(csv.DictReader(f))
    return [(int(r["env_steps"]), float(r["score"]), float(r["learned_return_mean"])) for r in rows]


def summary(rows, warmup=5000):
    steps, scores, learned = zip(*rows)
    past_warmup = [s for (t, s, _) in rows if t > warmup]
    selected = max(rows, key=lambda r: r[2])[1]
    return {
        "bc": scores[0],
        "mean_after_warmup": statistics.mean(past_warmup),
        "min_after_warmup": min(past_warmup),
        "best_after_warmup": max(past_warmup),
        "final": scores[-1],
        "last5": statistics.mean(scores[-5:]),
        "selected": selected,
    }


def main():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out, specs = sys.argv[1], sys.argv[2:]
    fig, ax = plt.subplots(figsize=(7, 4))
    keys = ["bc", "mean_after_warmup", "min_after_warmup", "best_after_warmup", "final", "last5", "selected"]
    print("| variant | seeds | " + " | ".join(keys) + " | lowest seed mean after warm-up |")
    print("|---|---|" + "---|" * (len(keys) + 1))
    for spec in specs:
        name, dirs = spec.split("=", 1)
        runs = [read(d) for d in dirs.split(",")]
        n = min(len(r) for r in runs)
        steps = [r[0] for r in runs[0][:n]]
        by_step = [[r[i][1] for r in runs] for i in range(n)]
        mean = [statistics.mean(v) for v in by_step]
        ax.plot(steps, mean, label=f"{name} (n={len(runs)})")
        ax.fill_between(steps, [min(v) for v in by_step], [max(v) for v in by_step], alpha=0.2)
        sums = [summary(r) for r in runs]
        cells = []
        for k in keys:
            vals = [s[k] for s in sums]
            cells.append(f"{statistics.mean(vals):.1f} ({', '.join(f'{v:.1f}' for v in vals)})")
        # The first goal: the mean over seeds at each evaluation step after the warm-up.
        lowest_mean = min(m for t, m in zip(steps, mean) if t > 5000)
        cells.append(f"{lowest_mean:.1f}")
        print(f"| {name} | {len(runs)} | " + " | ".join(cells) + " |")
    ax.set_xlabel("env steps")
    ax.set_ylabel("D4RL score (10 deterministic episodes)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, metadata={"Software": None})


if __name__ == "__main__":
    main()
