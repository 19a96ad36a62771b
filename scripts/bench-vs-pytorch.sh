#!/usr/bin/env bash
# Side-by-side speed of opt-pose and PyTorch on this machine: the same work, the same threads,
# the two sides alternating case by case, each case run ROUNDS times; prints a Markdown table of
# medians, the ratio opt/PyTorch and both peak memories (docs/benchmarks.md).
#
#   scripts/bench-vs-pytorch.sh [--rounds N] [--cases LIST] [--with-1b] [--threads N]
#
# LIST is a comma-separated subset of: block, block-small, block-1b, tiny, tiny-bwd, vits,
# vits-bwd, 1b (the last also with --with-1b; it takes minutes per run), matmul (2048³) and
# matmul-mlp (1024×512×2048, the block's first MLP product) — the raw matrix product both
# sides build on, for reading the block cases —, and object, object-bwd: the object branch at
# the paper's widths (keypoints to pose and reconstruction; scripts/bench/object_bench.py).
#
# A developer tool, never needed to train or test. It needs:
# - pip (a virtual environment is made in $BENCH_VENV, default ~/.cache/opt-pose/bench-venv,
#   with torch, numpy and safetensors from PyPI);
# - the reference VGGT code (facebookresearch/vggt at commit d3434b3, July 2025) checked out in
#   $VGGT_SRC: scripts/bench/torch_bench.py builds the reference modules from it;
# - for the object cases, the reference OPT-Pose code (colin-de/OPT-Pose at ede4e21) in
#   $OPT_SRC: scripts/bench/object_bench.py builds the object branch from it;
# - the opt binary, built here in release mode with the default features.
set -euo pipefail
cd "$(dirname "$0")/.."

rounds=2
threads=$(nproc)
cases="matmul,matmul-mlp,block,block-small,block-1b,tiny,tiny-bwd,vits,vits-bwd,object,object-bwd"
while [ $# -gt 0 ]; do
  case "$1" in
    --rounds) rounds="$2"; shift 2 ;;
    --cases) cases="$2"; shift 2 ;;
    --with-1b) cases="$cases,1b"; shift ;;
    --threads) threads="$2"; shift 2 ;;
    -h|--help) sed -n '2,21p' "$0"; exit 0 ;;
    *) echo "unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

: "${VGGT_SRC:?set VGGT_SRC to a checkout of facebookresearch/vggt at d3434b3}"
[ -d "$VGGT_SRC/vggt" ] || { echo "VGGT_SRC=$VGGT_SRC has no vggt/ package" >&2; exit 1; }
export VGGT_SRC
if [[ ",$cases," == *,object* ]]; then
  : "${OPT_SRC:?set OPT_SRC to a checkout of colin-de/OPT-Pose at ede4e21 (or drop the object cases)}"
  [ -f "$OPT_SRC/opt/models/vggt.py" ] || { echo "OPT_SRC=$OPT_SRC has no opt/models/vggt.py" >&2; exit 1; }
  export OPT_SRC
fi
venv="${BENCH_VENV:-${HOME:-/root}/.cache/opt-pose/bench-venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install --quiet torch numpy safetensors
fi
py="$venv/bin/python"

cargo build --release --quiet --bin opt
target="${CARGO_TARGET_DIR:-target}"
opt="$target/release/opt"

# Same threads on both sides; OpenBLAS overrides (set on some machines here) slow PyTorch's CPU
# kernels down, so they are cleared for this run only.
export RAYON_NUM_THREADS="$threads" TORCH_THREADS="$threads"
unset OPENBLAS_CORETYPE OPENBLAS_L2_SIZE

tiny=scripts/bench/vggt-tiny.toml
vits=scripts/bench/vggt-vits.toml
# case | opt arguments | PyTorch script (scripts/bench/) and its arguments | which line: step,
# forward or backward
spec() {
  case "$1" in
    block) echo "bench block|torch_bench.py block --steps 5|step" ;;
    block-small) echo "bench block --dim 256 --heads 4 --tokens 256 --batch 8|torch_bench.py block --dim 256 --heads 4 --tokens 256 --batch 8 --steps 5|step" ;;
    block-1b) echo "bench block --dim 1024 --heads 16 --tokens 1374 --batch 2 --blocks 1|torch_bench.py block --dim 1024 --heads 16 --tokens 1374 --batch 2 --blocks 1 --steps 5|step" ;;
    tiny) echo "bench vggt --model-config $tiny --size 518 --frames 2 --runs 3|torch_bench.py vggt --model-config $tiny --size 518 --frames 2 --runs 3|forward" ;;
    tiny-bwd) echo "bench vggt --model-config $tiny --size 518 --frames 2 --runs 3 --backward|torch_bench.py vggt --model-config $tiny --size 518 --frames 2 --runs 3 --backward|backward" ;;
    vits) echo "bench vggt --model-config $vits --size 224 --frames 2 --runs 3|torch_bench.py vggt --model-config $vits --size 224 --frames 2 --runs 3|forward" ;;
    vits-bwd) echo "bench vggt --model-config $vits --size 224 --frames 2 --runs 3 --backward|torch_bench.py vggt --model-config $vits --size 224 --frames 2 --runs 3 --backward|backward" ;;
    matmul) echo "bench matmul --reps 10|torch_bench.py matmul --reps 10|product" ;;
    matmul-mlp) echo "bench matmul --m 1024 --k 512 --n 2048 --reps 30|torch_bench.py matmul --m 1024 --k 512 --n 2048 --reps 30|product" ;;
    1b) echo "bench vggt --size 518 --frames 2 --runs 1|torch_bench.py vggt --size 518 --frames 2 --runs 1|forward" ;;
    object) echo "bench object-heads --runs 3|object_bench.py --runs 3|forward" ;;
    object-bwd) echo "bench object-heads --runs 3|object_bench.py --runs 3|backward" ;;
    *) echo "unknown case $1" >&2; exit 2 ;;
  esac
}

# Seconds of the wanted line of a run's output (ms/step lines are converted).
seconds() {
  local kind="$1" out="$2" line
  case "$kind" in
    step) line=$(grep -m1 'ms/step' <<<"$out") ;;
    forward) line=$(grep -m1 's/forward' <<<"$out") ;;
    backward) line=$(grep -m1 'forward+backward' <<<"$out") ;;
    product) line=$(grep -m1 'matmul' <<<"$out") ;;
  esac
  [ -n "$line" ] || { echo "no '$kind' line in:" >&2; echo "$out" >&2; exit 1; }
  if [ "$kind" = step ]; then
    sed -E 's/.*median ([0-9.]+) ms\/step.*/\1/' <<<"$line" | awk '{ printf "%.4f", $1 / 1000 }'
  elif [ "$kind" = product ]; then
    sed -E 's/.*median ([0-9.]+) ms.*/\1/' <<<"$line" | awk '{ printf "%.4f", $1 / 1000 }'
  else
    sed -E 's/.*median ([0-9.]+) s\/(forward|step).*/\1/' <<<"$line"
  fi
}

# Runs a command under /usr/bin/time; prints "<seconds> <peak MiB>".
measure() {
  local kind="$1"; shift
  local log out peak
  log=$(mktemp)
  out=$(/usr/bin/time -f 'PEAK_KB %M' "$@" 2>"$log") || { cat "$log" >&2; exit 1; }
  peak=$(grep -m1 PEAK_KB "$log" | awk '{ printf "%.0f", $2 / 1024 }')
  rm -f "$log"
  echo "$(seconds "$kind" "$out") $peak"
}

median() { tr ' ' '\n' | sort -g | awk '{ a[NR] = $1 } END { print a[int((NR + 1) / 2)] }'; }
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
echo "# opt vs PyTorch, $(date -u +%Y-%m-%d), $cpu, $(nproc) cores, $threads threads"
echo "# opt $(git rev-parse --short HEAD) (release, default features); $("$py" -c 'import torch; print("torch", torch.__version__)')"
echo
echo "| case | opt (s) | PyTorch (s) | ratio | opt peak MiB | PyTorch peak MiB |"
echo "|---|---|---|---|---|---|"
IFS=',' read -ra list <<<"$cases"
for c in "${list[@]}"; do
  IFS='|' read -r opt_args torch_args kind <<<"$(spec "$c")"
  ours=() theirs=() our_peak=0 their_peak=0
  for _ in $(seq "$rounds"); do
    # shellcheck disable=SC2086
    read -r t m <<<"$(measure "$kind" "$opt" $opt_args)"
    ours+=("$t"); [ "$m" -gt "$our_peak" ] && our_peak=$m
    # shellcheck disable=SC2086
    read -r t m <<<"$(measure "$kind" "$py" scripts/bench/$torch_args)"
    theirs+=("$t"); [ "$m" -gt "$their_peak" ] && their_peak=$m
  done
  a=$(echo "${ours[*]}" | median)
  b=$(echo "${theirs[*]}" | median)
  ratio=$(awk -v a="$a" -v b="$b" 'BEGIN { printf "%.2f", a / b }')
  echo "| \`$c\` (opt ${opt_args#bench }) | $a (${ours[*]}) | $b (${theirs[*]}) | **${ratio}×** | $our_peak | $their_peak |"
done
