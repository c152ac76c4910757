#!/usr/bin/env bash
# The native SAC update against a plain eager PyTorch one of the same networks, in one command: eager
# PyTorch (deploy/bench/eager-pytorch-sac.py), the native update (cargo bench -p prc-learner --bench
# sac_update), eager again, back to back on this machine. Ends with one JSON line: the native update's
# ms on one thread, both eager runs' ms, and eager / native for each.
#   bash deploy/bench/eager-ratio.sh
# PyTorch comes from a virtual environment made once under .deps/eager-venv (pip install torch==2.13.0,
# a few GB); PRC_EAGER_PYTHON names another python that has torch.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$root"
python=${PRC_EAGER_PYTHON:-}
if [ -z "$python" ]; then
  venv="$root/.deps/eager-venv"
  if [ ! -f "$venv/.done" ]; then
    echo "installing torch==2.13.0 into $venv (once)" >&2
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet torch==2.13.0
    touch "$venv/.done"
  fi
  python="$venv/bin/python"
fi
"$python" -c "import torch" 2> /dev/null || {
  echo "$python cannot import torch (set PRC_EAGER_PYTHON to a python that can)" >&2
  exit 2
}
# The native bench compares with the libtorch reference, which needs libtorch in .deps/.
bash deploy/setup.sh --reference
json_line() { grep "^{\"bench\": *\"$1\"" | tail -n 1; }
# A bench that fails leaves its line empty; the check below names it.
eager1=$("$python" deploy/bench/eager-pytorch-sac.py | json_line eager_pytorch_sac) || true
native=$(cargo bench --locked --quiet -p prc-learner --features reference --bench sac_update | json_line sac_update) || true
eager2=$("$python" deploy/bench/eager-pytorch-sac.py | json_line eager_pytorch_sac) || true
for line in "$eager1" "$native" "$eager2"; do
  if [ -z "$line" ]; then
    echo "a bench printed no JSON line (eager: '$eager1', native: '$native', eager: '$eager2')" >&2
    exit 1
  fi
  echo "$line" >&2
done
python3 - "$eager1" "$native" "$eager2" << 'PY'
import json
import sys

eager1, native, eager2 = (json.loads(s) for s in sys.argv[1:])
ms = native["ms_per_update"]
eager = [eager1["ms_per_update"], eager2["ms_per_update"]]
print(f"on {native['cpu']} ({native['isa']}): native {ms:.3f} ms an update on one thread, "
      f"eager PyTorch {eager[0]:.3f} / {eager[1]:.3f} ms: {eager[0] / ms:.2f}x / {eager[1] / ms:.2f}x",
      file=sys.stderr)
print(json.dumps({
    "bench": "eager_ratio",
    "cpu": native["cpu"],
    "isa": native["isa"],
    "native_ms_per_update": ms,
    "eager_ms_per_update": eager,
    "eager_over_native": [round(e / ms, 3) for e in eager],
    "torch": eager1["torch"],
}))
PY
