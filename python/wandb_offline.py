"""Copies prc runs' TensorBoard scalars into offline Weights & Biases runs (no network needed), one W&B
run per prc run, named by its path (dataset/seedS/method); `wandb sync DIR` uploads them later.

    pip install wandb tensorboard
    python python/wandb_offline.py runs/pipeline-halfcheetah-v5 --project prc
    wandb sync runs/pipeline-halfcheetah-v5/wandb/offline-run-*     # when online
"""

import argparse
import os

import wandb
from tensorboard.backend.event_processing import event_accumulator, event_multiplexer


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="a run directory, or a pipeline's or sweep's directory of runs")
    ap.add_argument("--project", default="prc")
    a = ap.parse_args()
    mux = event_multiplexer.EventMultiplexer(size_guidance={event_accumulator.SCALARS: 0})
    mux.AddRunsFromDirectory(a.dir)
    mux.Reload()
    for name in sorted(mux.Runs()):
        tags = mux.Runs()[name]["scalars"]
        steps = {}
        for tag in tags:
            for e in mux.Scalars(name, tag):
                steps.setdefault(e.step, {})[tag] = e.value
        label = os.path.basename(os.path.abspath(a.dir)) if name == "." else name
        run = wandb.init(mode="offline", project=a.project, name=label, dir=a.dir,
                         group=os.path.dirname(label) or None, reinit="finish_previous")
        for step in sorted(steps):
            run.log(steps[step], step=step)
        print(f"{label}: {len(tags)} scalars at {len(steps)} steps -> {run.dir}")
        run.finish()


if __name__ == "__main__":
    main()
