#!/usr/bin/env bash
# LeWM end to end on one rollout-shard set, then the detection-quality benchmark (docs/backbones.md, "LeWM"):
#   benchmarks/lewm_quality.sh ROLLOUTS OUT [extra detection_quality.py args, e.g. --no-probes]
# configs/predictor/lewm_cpu.yaml (encoder + predictor trained on round 0's train + calib, val for the checkpoint;
# the test fold is never read) -> configs/extract/lewm_cpu.yaml -> configs/eval/lewm_cpu.yaml.
# action_dim / chunk_len are read from ROLLOUTS/index.json; splits: OUT/splits.json (made 4:2:2 if absent,
# or ROLLOUTS/splits.json when it exists). EPOCHS overrides the config's max_epochs; CKPT extracts another checkpoint.
set -euo pipefail
ROLL=$1; OUT=$2; shift 2
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$HERE/.venv/bin/python}
FS=${FS:-$HERE/.venv/bin/foresight}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
read -r A C < <("$PY" -c "import json,sys; d=json.load(open(sys.argv[1])); print(d['action_dim'], d['chunk_len'])" "$ROLL/index.json")
if [ ! -f "$OUT/splits.json" ]; then
  if [ -f "$ROLL/splits.json" ]; then cp "$ROLL/splits.json" "$OUT/splits.json"; else "$FS" data split "$ROLL" --out "$OUT/splits.json" --ratios 4:2:2; fi
fi
P=$OUT/predictor
BB=--model.init_args.backbone.init_args
if [ ! -f "$P/checkpoints/best.ckpt" ]; then
  EP=${EPOCHS:+--trainer.max_epochs $EPOCHS}
  # shellcheck disable=SC2086
  "$FS" fit --config "$HERE/configs/predictor/lewm_cpu.yaml" --data.init_args.shards "$ROLL" \
    --data.init_args.split_file "$OUT/splits.json" $BB.action_dim "$A" $BB.chunk_len "$C" $EP \
    --trainer.default_root_dir "$P" --trainer.logger.init_args.save_dir "$P" \
    --trainer.callbacks.init_args.dirpath "$P/checkpoints" > "$OUT/predictor.log" 2>&1
fi
F=$OUT/features
if [ ! -f "$F/index.json" ]; then
  "$FS" extract --config "$HERE/configs/extract/lewm_cpu.yaml" --data.init_args.shards "$ROLL" \
    --model.init_args.predictor_checkpoint "${CKPT:-$P/checkpoints/best.ckpt}" \
    --trainer.callbacks.init_args.out_dir "$F" > "$OUT/extract.log" 2>&1
fi
# The predictor against copy-last (MSE in its own embedding space) at the kept epoch (lowest ratio).
"$PY" - "$P" "$OUT/predictor_summary.json" <<'PYEOF'
import csv, glob, json, sys
rows = [r for f in glob.glob(f"{sys.argv[1]}/logs/*/metrics.csv") for r in csv.DictReader(open(f)) if r.get("val/loss_pred")]
best = min(rows, key=lambda r: float(r["val/loss_pred"]) / float(r["val/loss_pred_copy_last"]))
keys = ("val/loss_pred", "val/loss_pred_copy_last", "val/loss_sigreg", "val/loss")
out = {"epoch": int(best["epoch"]), "epochs": len(rows), **{k: float(best[k]) for k in keys}}
out["ratio_to_copy_last"] = out["val/loss_pred"] / out["val/loss_pred_copy_last"]
out["per_epoch"] = [{k: float(r[k]) for k in ("epoch", "val/loss_pred", "val/loss_pred_copy_last", "val/loss_sigreg")} for r in rows]
json.dump(out, open(sys.argv[2], "w"), indent=1)
print("predictor:", json.dumps(out))
PYEOF
"$PY" "$HERE/benchmarks/detection_quality.py" --features "$F" --rollouts "$ROLL" --splits "$OUT/splits.json" \
  --out "$OUT/bench" --config "$HERE/configs/eval/lewm_cpu.yaml" --name "$(basename "$ROLL") lewm_cpu" "$@"
