#!/usr/bin/env bash
# The check for a GPU machine: the GPU backend beside flex on the same machine, in one table.
#
#   scripts/gpu-check.sh prepare      # here: build `opt` (release) and the parity tests (the test
#                                     # profile) with --features wgpu
#                                     # into target/gpu-check/ (a machine without network cannot
#                                     # fetch crates, so the binaries travel there)
#   scripts/gpu-check.sh run          # there (or here, on the software Vulkan device): the table
#                                     # (carry target/gpu-check.tar.xz to the GPU machine)
#
# `run` does, each step timed: `opt devices`; the parity tests on the GPU (OPT_DEVICE=$DEVICE);
# `opt bench block`, `vggt`, `model` and `train-step` on the GPU and on flex, `train-step` on the
# GPU in each of $PRECISIONS (mixed precision, default f16); $STEPS quickstart steps on the
# GPU (the objective's first and last logged values, s/step); and prints one Markdown table
# (docs/benchmarks.md, "GPU check"). It stops each step at its share of $BUDGET_S seconds.
#
# Environment: DEVICE (wgpu; vulkan or cuda where built in), STEPS (300), BUDGET_S (540),
# PRECISIONS ("f16"; "f16 bf16" on CUDA),
# OUT (target/gpu-check/out), and the benchmarks' arguments BLOCK_ARGS, VGGT_ARGS (VGGT-1B at
# 518² by default), MODEL_ARGS, TRAIN_STEP_ARGS — smaller on the software device, whose shaders run on the CPU.
set -uo pipefail
cd "$(dirname "$0")/.."

dir=target/gpu-check
device=${DEVICE:-wgpu}
steps=${STEPS:-300}
budget=${BUDGET_S:-540}
out=${OUT:-$dir/out}
parity_tests=(vggt_parity sonata_parity opt_pose_parity object_parity camera_parity pose_parity)

prepare() {
  mkdir -p "$dir/tests"
  cargo build --release --locked --features wgpu --bin opt || exit 1
  cp "${CARGO_TARGET_DIR:-target}/release/opt" "$dir/opt"
  local listing
  # The test profile (optimised, as the README's test command builds it): the same artifacts,
  # so a machine that has run the tests builds nothing more.
  listing=$(cargo test --locked --workspace --features wgpu --no-run \
    --message-format=json "${parity_tests[@]/#/--test=}" 2>/dev/null) || exit 1
  for t in "${parity_tests[@]}"; do
    exe=$(grep -o "\"executable\":\"[^\"]*/$t-[0-9a-f]*\"" <<<"$listing" | head -1 | cut -d'"' -f4)
    [ -n "$exe" ] && cp "$exe" "$dir/tests/$t"
  done
  # The binaries travel to the GPU machine (64 MiB in all): without their debug sections, in
  # one xz archive that `run` unpacks. They share most of their code (Burn, CubeCL, wgpu), which
  # a dictionary as large as the archive's contents finds: ~500 MB → ~50 MB (~6 min, 5 GB of
  # memory, single-threaded; the default 8 MiB dictionary gives ~80 MB).
  strip "$dir/opt" "$dir"/tests/* 2>/dev/null || true
  tar -C "$dir" -cf - opt tests | xz -T1 --lzma2=preset=6,dict=512MiB >target/gpu-check.tar.xz \
    || exit 1
  du -sh "$dir" target/gpu-check.tar.xz
}

# `timed NAME SECONDS CMD...`: runs CMD with a time limit, logs to $out/NAME.log, prints the
# seconds it took and whether it passed.
timed() {
  local name=$1 limit=$2
  shift 2
  local start rc
  start=$(date +%s.%N)
  timeout "$limit" "$@" >"$out/$name.log" 2>&1
  rc=$?
  local took
  took=$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }')
  case $rc in
    0) echo "ok|$took" ;;
    124) echo "timed out|$took" ;;
    *) echo "failed ($rc)|$took" ;;
  esac
}

# A log's summary: its last line (or its first matching PATTERN), without the device's long name.
figure() {
  local pattern=${2:-.}
  grep -v '^[[:space:]]*$' "$out/$1.log" | grep -E "$pattern" | { [ "$pattern" = . ] && tail -1 || head -1; } | sed -E 's/Device<[^>]*>+//; s/^[[:space:]]+//' \
    | cut -c1-110
}

run() {
  if [ ! -x "$dir/opt" ] && [ -f target/gpu-check.tar.xz ]; then
    mkdir -p "$dir" && tar -C "$dir" -xJf target/gpu-check.tar.xz
  fi
  local opt=${OPT_BIN:-$dir/opt}
  [ -x "$opt" ] || { echo "no $opt: run '$0 prepare' first (or set OPT_BIN)" >&2; exit 1; }
  mkdir -p "$out"
  local share=$((budget / 10))
  rows=()
  r=$(timed devices 60 "$opt" devices)
  rows+=("| \`opt devices\` | ${r%%|*} | ${r##*|} | $(head -1 "$out/devices.log") |")
  for t in "${parity_tests[@]}"; do
    if [ -x "$dir/tests/$t" ]; then
      r=$(OPT_DEVICE=$device OPT_FIXTURES=$(pwd)/fixtures timed "$t" "$share" "$dir/tests/$t")
      rows+=("| parity \`$t\` on $device | ${r%%|*} | ${r##*|} | $(grep -m1 -E '^test result' "$out/$t.log") |")
    fi
  done
  for b in "block ${BLOCK_ARGS:-}" "vggt ${VGGT_ARGS:-}" "model ${MODEL_ARGS:-}" \
    "train-step ${TRAIN_STEP_ARGS:-}"; do
    name=${b%% *}
    for d in "$device" flex; do
      # shellcheck disable=SC2086
      r=$(timed "bench-$name-$d" "$share" "$opt" --device "$d" bench $b)
      # train-step's summary is its first line, the parts' table follows.
      rows+=("| \`opt bench $name\` on $d | ${r%%|*} | ${r##*|} | $(figure "bench-$name-$d" "$([ "$name" = train-step ] && echo median || echo .)") |")
    done
  done
  # The training step in mixed precision (run.precision), beside the float32 rows above.
  for p in ${PRECISIONS:-f16}; do
    # shellcheck disable=SC2086
    r=$(timed "bench-train-step-$device-$p" "$share" "$opt" --device "$device" bench train-step \
      ${TRAIN_STEP_ARGS:-} --set "run.precision=\"$p\"")
    rows+=("| \`opt bench train-step\` on $device, $p | ${r%%|*} | ${r##*|} | $(figure "bench-train-step-$device-$p" median) |")
  done
  local run_dir=$out/quickstart
  rm -rf "$run_dir"
  r=$(timed "train-$device" $((budget * 3 / 10)) "$opt" --device "$device" train \
    --config configs/quickstart.toml --set "run.output_dir=\"$run_dir\"" \
    --set "run.steps=$steps" --set run.eval_every=0 --set run.checkpoint_every=0 \
    --set data.eval_samples=4)
  local first last
  first=$(grep -m1 -o '"objective":[0-9.e+-]*' "$run_dir/metrics.jsonl" 2>/dev/null | cut -d: -f2)
  last=$(grep -o '"objective":[0-9.e+-]*' "$run_dir/metrics.jsonl" 2>/dev/null | tail -1 | cut -d: -f2)
  rows+=("| $steps quickstart steps on $device | ${r%%|*} | ${r##*|} | objective ${first:-?} → ${last:-?} |")

  echo
  local adapter
  adapter=$(vulkaninfo --summary 2>/dev/null | grep -m1 deviceName | sed 's/.*= //')
  echo "GPU check, $(date -u +%Y-%m-%d), device $device${adapter:+ ($adapter)}"
  echo "CPU: $(lscpu | grep -m1 'Model name' | sed 's/.*: *//'), $(nproc) threads"
  echo
  echo "| step | result | seconds | figure |"
  echo "|---|---|---|---|"
  printf '%s\n' "${rows[@]}"
  echo
  echo "logs: $out"
}

case "${1:-run}" in
  prepare) prepare ;;
  run) run ;;
  *) echo "usage: $0 prepare|run" >&2; exit 2 ;;
esac
