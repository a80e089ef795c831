# Sourced by the device scripts (benchmarks/gpu_run.sh, benchmarks/upper_jax_check.sh): parts of one call
# under one deadline, so the call ends inside its limit and what ran is kept. Expects $budget (seconds in
# all) and $log (the file every part's output goes to); $PART_FILTER, where a script sets it, names the
# parts to run (unset: every part).
start=$(date +%s)
left() { echo $(( budget - ($(date +%s) - start) )); }
part() {   # part NAME MIN_SECONDS COMMAND...: runs COMMAND with what is left, if at least MIN_SECONDS
    local name=$1 min=$2; shift 2
    if [[ -n "${PART_FILTER:-}" ]]; then case " $PART_FILTER " in *" $name "*) ;; *) return ;; esac; fi
    local t; t=$(left)
    if (( t < min )); then echo "== $name: not run ($t s left, needs $min)" | tee -a "$log"; return; fi
    echo "== $name ($t s left) $(date -u +%T)" | tee -a "$log"
    local t0 rc; t0=$(date +%s)
    timeout "$t" "$@" >>"$log" 2>&1; rc=$?
    echo "== $name: exit $rc after $(( $(date +%s) - t0 )) s" | tee -a "$log"
}
