#!/usr/bin/env bash
# The smoke run of every benchmark script (CI runs it from .ci/run): tiny sizes, float64,
# JSON into a temporary folder (never benchmarks/results/). A script's output is shown
# only when it fails; any failure fails the run, and so does a benchmarks/*.py script
# that is neither listed below nor skipped with a reason.
#
#     bash benchmarks/run_smoke.sh          # one script at a time
#     bash benchmarks/run_smoke.sh -j 2     # two lanes side by side (one per CPU core)
#
# Smoke runs are bound by tracing and XLA's CPU compilation (with the default flags a
# Controller.step compiles in 30 to 50 s, almost all of it LLVM code generation), so they
# compile without LLVM optimisation and with XLA's older loop emitters, several times
# faster to compile (smoke timings are not results), and share one persistent
# compilation cache: mpc_profile, mpc_step and scenarios jit the same Controller.step and
# closed-loop tick, so the lane that runs them in that order compiles each once.
set -euo pipefail
cd "$(dirname "$0")/.."

jobs=1
if [[ "${1:-}" == "-j" ]]; then
    jobs=${2:-}
fi
if [[ "$jobs" != 1 && "$jobs" != 2 ]]; then
    echo "usage: $0 [-j 1|2]" >&2
    exit 2
fi

# Lanes run one after the other (jobs 1) or side by side (jobs 2); inside a lane the
# scripts run in order. Each entry: the script and its smoke arguments.
lane_a=("mpc_profile.py" "mpc_step.py --dtypes float64" "scenarios.py" "start_costs.py")
lane_b=("contact_step.py --dtypes float64" "vs_crocoddyl.py"
        "gait_sweep.py --grid att=20,400 --obstacle" "deploy_loop.py"
        "montecarlo_scaling.py" "tick_compare.py"
        "montecarlo_compare.py --a benchmarks/results/montecarlo_factors_mjx_s34mjx_hop200_hop_all.json.gz --b benchmarks/results/montecarlo_factors_mjx_s31mjx_hop200_hop_all.json.gz")
# Scripts not smoke-run here, with the reason.
declare -A skipped=(
    [montecarlo_baseline.py]="its smoke run takes about 4 minutes of CPU; run it by hand"
    [sysid_trajectory.py]="its smoke run compiles three closed loops and six fits (about 9 minutes of CPU); tests/test_sysid.py covers the fit"
    [montecarlo_factors.py]="its smoke run compiles a Monte Carlo batch per scenario (about 2 minutes of CPU each); run it by hand"
    [montecarlo_seeds.py]="its smoke run compiles two Monte Carlo batches (about 3 minutes of CPU); run it by hand"
    [montecarlo_models.py]="its smoke run compiles a Monte Carlo batch (about 80 s of CPU); run it by hand"
    [sysid_montecarlo.py]="its smoke run compiles two closed loops, a fit and two Monte Carlo batches (about 6 minutes of CPU); run it by hand"
)

declare -A listed=()
for entry in "${lane_a[@]}" "${lane_b[@]}"; do
    listed[${entry%% *}]=1
done
for path in benchmarks/*.py; do
    script=$(basename "$path")
    if [[ "$script" != _* && -z "${listed[$script]:-}" && -z "${skipped[$script]:-}" ]]; then
        echo "smoke: benchmarks/$script is in no lane of benchmarks/run_smoke.sh" >&2
        exit 1
    fi
done
for script in "${!skipped[@]}"; do
    echo "smoke: skipping benchmarks/$script (${skipped[$script]})"
done

out=$(mktemp -d "${TMPDIR:-/tmp}/dash_bench_smoke.XXXXXX")
trap 'rm -rf "$out"' EXIT
export JAX_COMPILATION_CACHE_DIR="$out/jax_cache"
export XLA_FLAGS="${XLA_FLAGS:-} --xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"

smoke() {  # smoke SCRIPT [ARGS...]
    local script=$1
    shift
    local start=$SECONDS log="$out/${script%.py}.log"
    if ! python "benchmarks/$script" --smoke --out "$out" "$@" >"$log" 2>&1; then
        cat "$log"
        echo "smoke: benchmarks/$script $* FAILED" >&2
        return 1
    fi
    grep -h "crocoddyl is not installed" "$log" || true
    echo "smoke: benchmarks/$script $* ok ($((SECONDS - start)) s)"
}

lane() {  # lane ENTRY...: the entries in order, stopping at the first failure
    local entry
    for entry in "$@"; do
        # shellcheck disable=SC2086  # an entry is the script and its words
        smoke $entry || return 1
    done
}

total=$SECONDS
if [[ "$jobs" == 1 ]]; then
    lane "${lane_a[@]}"
    lane "${lane_b[@]}"
else
    lane "${lane_a[@]}" &
    a=$!
    lane "${lane_b[@]}" &
    b=$!
    status=0
    wait "$a" || status=1
    wait "$b" || status=1
    if [[ "$status" != 0 ]]; then
        exit 1
    fi
fi
echo "smoke: every benchmark script ran ($((SECONDS - total)) s, $jobs lane(s) at a time)"
