#!/bin/bash
# Several Monte Carlo runs side by side on one GPU, each under a time limit:
#
#     bash benchmarks/side_by_side.sh "it1|hop|700|--mpc iterations=1" \
#         "mjx|fly|200|--plant mjx" \
#         "it3b|traverse|240|--mpc iterations=3 --seeds $(seq -s ' ' 300 539)"
#
# Each spec NAME|SCENARIO|TRIALS|EXTRA starts one process of
#     python benchmarks/montecarlo_factors.py --arms all --save-reports --trials TRIALS
#         --batch TRIALS --scenarios SCENARIO --tag _NAME_SCENARIO<TRIALS> EXTRA
# (one batch: on a GPU a batch of a few hundred trials takes about as long as a smaller
# one, so one batch per run is fastest). The processes share the GPU; each gets
# 0.92 / (number of specs) of its memory (MEMFRAC overrides) and is stopped after
# LIMIT seconds (default 560; a stopped run writes nothing, so size runs to fit). JSON,
# per-trial reports and one log per run go to RESULTS (default a new temporary folder),
# then all of it is tarred to $OUT/res.tgz when OUT is set (a device call's output
# folder). Exits 1 if any run failed or was stopped. Pool or compare the reports
# afterwards with benchmarks/montecarlo_compare.py.
set -u
if [[ $# -lt 1 ]]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
cd "$(dirname "$0")/.." || exit 2
RESULTS=${RESULTS:-$(mktemp -d "${TMPDIR:-/tmp}/side_by_side.XXXXXX")}
LIMIT=${LIMIT:-560}
mkdir -p "$RESULTS"
echo "results in $RESULTS"
frac=$(python3 -c "print(round(0.92 / $#, 3))")
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEMFRAC:-$frac} PYTHONUNBUFFERED=1
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$(pwd)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$RESULTS/gpu.txt" 2>&1
start=$(date +%s)
pids=()
set -f  # EXTRA's words are split, never glob-expanded
for spec in "$@"; do
    IFS='|' read -r name scenario trials extra <<< "$spec"
    tag="_${name}_${scenario}${trials}"
    log="$RESULTS/log${tag}.txt"
    # shellcheck disable=SC2086  # EXTRA is several words
    ( timeout "$LIMIT" python benchmarks/montecarlo_factors.py --arms all --save-reports \
        --out "$RESULTS" --trials "$trials" --batch "$trials" --scenarios "$scenario" \
        --tag "$tag" $extra > "$log" 2>&1
      rc=$?
      echo "rc=$rc after $(( $(date +%s) - start )) s" >> "$log"
      exit "$rc" ) &
    pids+=($!)
done
set +f
failed=0
for pid in "${pids[@]}"; do
    wait "$pid" || failed=1
done
echo "all done in $(( $(date +%s) - start )) s" | tee -a "$RESULTS/gpu.txt"
tail -n 2 "$RESULTS"/log*.txt
if [[ -n "${OUT:-}" ]]; then
    tar czf "$OUT/res.tgz" -C "$RESULTS" .
fi
exit "$failed"
