#!/usr/bin/env bash
# Builds `opt` once per CPU backend variant and runs the transformer-block forward+backward
# micro-benchmark on each, so the fastest can be the default (docs/benchmarks.md).
#
#   scripts/bench-backends.sh build   # compile every variant (each in its own target dir)
#   scripts/bench-backends.sh run     # run the benchmark on every variant that built
#
# Extra arguments after `run` go to `opt bench block` (e.g. --dim 256 --tokens 512).
set -uo pipefail
cd "$(dirname "$0")/.."

variants=(
  "flex-x86v4|flex|--features flex,x86-v4"
  "flex|flex|--features flex"
  "ndarray|ndarray|--features ndarray"
  "cubecl-cpu|cpu|--features cpu"
)
root=${BENCH_TARGET_ROOT:-target/bench}

mode=${1:-run}
shift || true
for v in "${variants[@]}"; do
  IFS='|' read -r name device features <<<"$v"
  dir="$root/$name"
  case "$mode" in
    build)
      echo "== building $name ($features)"
      start=$(date +%s)
      # shellcheck disable=SC2086
      if CARGO_TARGET_DIR="$dir" cargo build --release --no-default-features $features --bin opt >"$dir.build.log" 2>&1; then
        echo "   built in $(( $(date +%s) - start )) s"
      else
        echo "   FAILED after $(( $(date +%s) - start )) s (see $dir.build.log)"
      fi
      ;;
    run)
      if [ -x "$dir/release/opt" ]; then
        echo "== $name"
        "$dir/release/opt" --device "$device" bench block "$@"
      else
        echo "== $name: not built (run '$0 build' first)"
      fi
      ;;
    *) echo "usage: $0 build|run [bench args]"; exit 2 ;;
  esac
done
