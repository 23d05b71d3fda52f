#!/usr/bin/env bash
# The whole CPU pipeline on one rollout-shard set, then the detection-quality benchmark (docs/quality.md):
#   benchmarks/detection_quality_pipeline.sh ROLLOUTS OUT {tiny|cpu_small} [extra benchmark args...]
# tiny      = "before": configs/predictor/tiny.yaml (12 epochs) -> configs/extract/tiny.yaml ->
#             configs/eval/tiny.yaml + configs/demo/eval.yaml (the documented CPU pipeline of issue 15)
# cpu_small = "after":  configs/{predictor,extract,eval}/cpu_small.yaml
# action_dim / chunk_len are read from ROLLOUTS/index.json; splits: 3 folds, seed 0 (OUT/splits.json).
set -euo pipefail
ROLL=$1; OUT=$2; MODE=$3; shift 3
HERE=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$HERE/.venv/bin/python}
FS=${FS:-$HERE/.venv/bin/foresight}
export OMP_NUM_THREADS=1
mkdir -p "$OUT"
read -r A C < <("$PY" -c "import json,sys; d=json.load(open(sys.argv[1])); print(d['action_dim'], d['chunk_len'])" "$ROLL/index.json")
RATIOS=$([ "$MODE" = cpu_small ] && echo "4:2:2" || echo "6:1:1")
[ -f "$OUT/splits.json" ] || "$FS" data split "$ROLL" --out "$OUT/splits.json" --ratios "$RATIOS"
P=$OUT/predictor
BB=--model.init_args.backbone.init_args
if [ ! -f "$P/checkpoints/best.ckpt" ]; then
  rm -rf "$P"
  EPOCHS=$([ "$MODE" = tiny ] && echo "--trainer.max_epochs 12" || echo "")
  # shellcheck disable=SC2086
  "$FS" fit --config "$HERE/configs/predictor/$MODE.yaml" --data.init_args.shards "$ROLL" \
    --data.init_args.split_file "$OUT/splits.json" $BB.action_dim "$A" $BB.chunk_len "$C" $EPOCHS \
    --data.init_args.num_workers 0 --trainer.default_root_dir "$P" --trainer.logger.init_args.save_dir "$P" \
    --trainer.callbacks.init_args.dirpath "$P/checkpoints" > "$OUT/predictor.log" 2>&1
fi
F=$OUT/features
if [ ! -f "$F/index.json" ]; then
  if [ "$MODE" = tiny ]; then
    "$FS" extract --config "$HERE/configs/extract/tiny.yaml" --data.init_args.shards "$ROLL" \
      $BB.action_dim "$A" $BB.chunk_len "$C" --model.init_args.predictor_checkpoint "$P/checkpoints/best.ckpt" \
      --trainer.callbacks.init_args.out_dir "$F" > "$OUT/extract.log" 2>&1
  else
    "$FS" extract --config "$HERE/configs/extract/cpu_small.yaml" --data.init_args.shards "$ROLL" \
      --model.init_args.predictor_checkpoint "$P/checkpoints/best.ckpt" \
      --trainer.callbacks.init_args.out_dir "$F" > "$OUT/extract.log" 2>&1
  fi
fi
if [ "$MODE" = tiny ]; then
  CFG=(--config "$HERE/configs/eval/tiny.yaml" --config "$HERE/configs/demo/eval.yaml")
else
  CFG=(--config "$HERE/configs/eval/cpu_small.yaml")
fi
"$PY" "$HERE/benchmarks/detection_quality.py" --features "$F" --rollouts "$ROLL" --splits "$OUT/splits.json" \
  --out "$OUT/bench" "${CFG[@]}" --name "$(basename "$ROLL") $MODE" "$@"
# The predictor against copy-last at its selected (lowest val/loss) epoch.
"$PY" - "$P" "$OUT/predictor_summary.json" <<'PYEOF'
import csv, glob, json, sys
rows = [r for f in glob.glob(f"{sys.argv[1]}/logs/*/metrics.csv") for r in csv.DictReader(open(f)) if r.get("val/loss")]
best = min(rows, key=lambda r: float(r["val/loss"]))
keys = ("val/loss", "val/copy_loss", "val/loss_tf", "val/copy_loss_tf")
out = {"epoch": int(best["epoch"]), "epochs": len(rows), **{k: float(best[k]) for k in keys if best.get(k)}}
out["ratio_to_copy_last"] = out["val/loss"] / out["val/copy_loss"]
json.dump(out, open(sys.argv[2], "w"), indent=1)
print("predictor:", json.dumps(out))
PYEOF
