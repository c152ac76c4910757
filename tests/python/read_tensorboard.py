"""Reads a run directory's TensorBoard event files with TensorBoard's own reader and prints every scalar
as JSON: {tag: [[step, value], ...]}, and, for a directory of runs, the run names TensorBoard gives them.

    python read_tensorboard.py RUN_DIR            # one run's scalars
    python read_tensorboard.py --runs SWEEP_DIR    # the runs one `tensorboard --logdir` shows
"""

import json
import sys

from tensorboard.backend.event_processing import event_accumulator, event_multiplexer


def scalars(run_dir):
    acc = event_accumulator.EventAccumulator(run_dir, size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def runs(logdir):
    mux = event_multiplexer.EventMultiplexer()
    mux.AddRunsFromDirectory(logdir)
    return sorted(mux.Runs())


if __name__ == "__main__":
    if sys.argv[1] == "--runs":
        print(json.dumps(runs(sys.argv[2])))
    else:
        print(json.dumps(scalars(sys.argv[1])))
