#!/usr/bin/env bash
# The GPU measurements still owed to the open performance targets, sized to the device time at hand.
# Usage (on the device machine, .whl and .gl carried): bash bench/run_pending.sh [full|medium|small|tiny]
#   full   (~8 min): reward fused vs xla attention, DINOv2 fp32 flash vs xla vs PyTorch at batch 64 and 256,
#                    IQL merged passes (both modes) vs separate, and the same IQL under CUDA graphs
#   medium (~5.5 min): reward, encoders, IQL merged (actor+targets) vs separate
#   small  (~4 min): reward, IQL merged vs separate, DINOv2 at batch 256 only
#   tiny   (~2 min): IQL merged vs separate
# What each result decides: rewind_jax/reward/trainer.py AUTO_FUSED_ON_GPU (fused >= 100 steps/s end to end
# with the xla run's last loss), rewind_jax/encoders/dinov2.py AUTO_FLOAT32_GPU (flash >= PyTorch at
# batch 64-256), rewind_jax/rl/iql.py AUTO_MERGED_PASSES_GPU (a merged variant beats fused+unroll4).
set -u
here=$(dirname "$0")
reward="--no-oxe --no-cost-analysis --attention fused,xla"
enc="--dtypes float32 --min-time 0.2 --f32-attention xla,flash"
case ${1:-full} in
full)
  DEADLINE=480 REWARD_LIMIT=130 REWARD_ARGS="$reward" ENCODERS_LIMIT=80 ENCODERS_ARGS="--batches 64,256 $enc" \
  IQL_LIMIT=140 IQL_ARGS="--dtype bfloat16" IQL_VARIANTS="fused+unroll4+merged,fused+unroll4,fused+unroll4+mergedactor" \
  IQLGRAPH_LIMIT=90 IQLGRAPH_ARGS="--dtype bfloat16" IQLGRAPH_VARIANTS="fused+unroll4,fused+unroll4+merged" \
    bash "$here/run_gpu.sh" reward encoders iql iqlgraph ;;
medium)
  DEADLINE=330 REWARD_LIMIT=110 REWARD_ARGS="$reward" ENCODERS_LIMIT=70 ENCODERS_ARGS="--batches 64,256 $enc" \
  IQL_LIMIT=125 IQL_ARGS="--dtype bfloat16" IQL_VARIANTS="fused+unroll4+merged,fused+unroll4" \
    bash "$here/run_gpu.sh" reward encoders iql ;;
small)
  DEADLINE=255 REWARD_LIMIT=100 REWARD_ARGS="$reward" IQL_LIMIT=90 IQL_ARGS="--dtype bfloat16" \
  IQL_VARIANTS="fused+unroll4+merged,fused+unroll4" ENCODERS_LIMIT=60 ENCODERS_ARGS="--batches 256 $enc" \
    bash "$here/run_gpu.sh" reward iql encoders ;;
tiny)
  DEADLINE=130 IQL_LIMIT=110 IQL_ARGS="--dtype bfloat16" IQL_VARIANTS="fused+unroll4+merged,fused+unroll4" \
    bash "$here/run_gpu.sh" iql ;;
*) echo "run_pending.sh: unknown size '$1' (expected full, medium, small or tiny)" >&2; exit 2 ;;
esac
