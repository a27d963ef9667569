#!/usr/bin/env bash
# Trains (or resumes) the default model: the "small" config on procedural materials plus the
# shared CC0 library minus the held-out materials of models/default/HELDOUT.csv.
#   KIMG (default 1000: train until stopped), THREADS (torch threads, default 1)
#   PADDING=circular: fine-tune FROM (default models/default/model.pt) with circular padding
#     (maps that tile, no rim at the edges), in training-runs/circular/; the default model
#     already has it (it is such a fine-tune, of models/default/training-state.pt), and a run
#     goes on with its checkpoint's padding; FROM=models/default/training-state-circular.pt
#     goes on where that fine-tune stopped, past the default model's snapshot
#   CONFIG=small-hires: a candidate, twice the channels from 64 px up, in
#     training-runs/hires/, starting from models/default/training-state-hires.pt (the committed
#     state of that run) if there is one, else from the default model grown into the wider
#     network with the same outputs (python -m mgan_training.widen_cli)
#   RUNS (the parent of the run folders), FROM (the checkpoint a new run starts from)
# The run folder is under $RUNS (training-runs/default/ by default); --resume auto continues
# after a kill.
set -euo pipefail
cd "$(dirname "$0")/.."
LIB=../shared/data/materials
OUT=training-data/library-train
mkdir -p "$OUT"
python3 - "$LIB" "$OUT" <<'PY'
import csv, os, sys
lib, out = sys.argv[1], sys.argv[2]
held = {(r["source"], r["material"]) for r in csv.DictReader(open("models/default/HELDOUT.csv"))}
rows = list(csv.DictReader(open(os.path.join(lib, "index.csv"))))
keep = [r for r in rows if (r["source"], r["material"]) not in held]
with open(os.path.join(out, "index.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(keep)
for src in sorted({r["source"] for r in keep}):
    link = os.path.join(out, src)
    if not os.path.islink(link):
        os.symlink(os.path.relpath(os.path.join(lib, src), out), link)
print(f"training library: {len(keep)} of {len(rows)} materials ({len(rows) - len(keep)} held out)")
PY
export OMP_NUM_THREADS="${THREADS:-1}"
CONFIG=${CONFIG:-small}
PADDING_ARGS=()
case "$CONFIG" in
  small) ;;
  small-hires)
    if [ -n "${PADDING:-}" ]; then
      echo "train_default.sh: PADDING is for CONFIG=small (small-hires grows the default model, which keeps its circular padding)" >&2
      exit 2
    fi
    RUNS=${RUNS:-training-runs/hires}
    if [ -f models/default/training-state-hires.pt ]; then
      FROM=${FROM:-models/default/training-state-hires.pt}
    elif [ -z "${FROM:-}" ]; then
      FROM=training-data/hires-start.pt
      # grown again when the default model is newer than the grown copy
      [ "$FROM" -nt models/default/model.pt ] || .venv/bin/python -m \
          mgan_training.widen_cli models/default/model.pt --config small-hires \
          --out "$FROM" --force
    fi ;;
  *) echo "train_default.sh: CONFIG must be small or small-hires, found $CONFIG" >&2; exit 2 ;;
esac
if [ "${PADDING:-}" = circular ]; then
  RUNS=${RUNS:-training-runs/circular}
  FROM=${FROM:-models/default/model.pt}
  PADDING_ARGS=(--padding circular)
fi
RUNS=${RUNS:-training-runs/default}
# without a local run, continue from the committed state that has trained longest: the model
# (a full checkpoint: G, G_ema, D and the optimizer states) or a state of a run that went on
# past it (committed when a session stops), if it has the model's padding
if ls "$RUNS"/*/latest.pt >/dev/null 2>&1; then
  RESUME=auto
  PADDING_ARGS=()                  # a run goes on with its own padding
elif [ -n "${FROM:-}" ]; then
  RESUME=$FROM
else
  RESUME=$(.venv/bin/python - <<'PY'
import os, torch
best, kimg, padding = "auto", -1.0, None
for p in ("models/default/model.pt", "models/default/training-state.pt",
          "models/default/training-state-circular.pt"):
    if os.path.exists(p):
        ck = torch.load(p, map_location="cpu", weights_only=False)
        k, pad = float(ck.get("kimg", 0.0)), ck["G_config"].get("padding", "zeros")
        padding = pad if padding is None else padding
        if k > kimg and pad == padding:
            best, kimg = p, k
print(best)
PY
)
fi
echo "resume: $RESUME"
exec .venv/bin/mgan-train --data "mix:procedural,$OUT" --config "$CONFIG" --batch 8 \
    --kimg "${KIMG:-1000}" --outdir "$RUNS" --resume "$RESUME" "${PADDING_ARGS[@]}" \
    --snapshot-kimg 2 --sample-kimg 2 --seed 0 --workers 1
