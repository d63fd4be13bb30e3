#!/bin/bash
# Sharded steerability evaluation on Slurm: one shard per array task, then one merge job.
#
#   tools/slurm_eval.sh submit 8 ckpt/base/policy base runs/slurm          # 8 shards + the merge, from the repo
#   tools/slurm_eval.sh submit 8 ckpt/base/policy base runs/slurm --single-task 20   # more compare_policies flags
#
# `submit N CKPT LABEL OUT [FLAGS]` runs `sbatch --array=0-(N-1)` of this script (mode shard) and an
# `sbatch --dependency=afterok:<array job>` merge job (mode merge). Shard I runs
#   tools/compare_policies.py --checkpoints CKPT --labels LABEL --shard I/N --private-port P --out OUT/shard-I FLAGS
# (its own sim and policy on a private port of its node: 7000 + I % 900), resumable: requeue or resubmit the
# same command and finished rollouts are kept. The merge runs tools/merge_eval.py OUT/shard-*/LABEL --out OUT/LABEL.
# OUT must be on a filesystem every node sees. DRY_RUN=1 prints the commands instead of running them.
# Slurm sets SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT for the shards; the submit step passes N and
# the arguments on through the environment (RESTEER_SHARDS) and the command line.
#SBATCH --job-name=resteer-eval
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
#SBATCH --output=slurm-%x-%A_%a.out
set -euo pipefail

die() { echo "error: $*" >&2; exit 1; }
run() { if [ "${DRY_RUN:-0}" = 1 ]; then echo "$*"; else "$@"; fi; }

# a batch job runs a spooled copy of this script: the repository comes from the submit step (RESTEER_ROOT)
ROOT=${RESTEER_ROOT:-$(cd "$(dirname "$0")/.." && pwd)}
PY=${RESTEER_PYTHON:-$ROOT/.venv/bin/python}
PORT_BASE=7000
PORT_SPAN=900

mode=${1:-}
[ -n "$mode" ] || die "usage: $0 submit N CKPT LABEL OUT [compare_policies flags] (or: shard|merge CKPT LABEL OUT [flags])"
shift

case "$mode" in
submit)
    [ $# -ge 4 ] || die "submit N CKPT LABEL OUT [flags]: missing arguments"
    n=$1; shift
    [[ "$n" =~ ^[1-9][0-9]*$ ]] || die "submit: N must be a positive integer, not '$n'"
    if [ "${DRY_RUN:-0}" = 1 ]; then
        echo "sbatch --parsable --array=0-$((n - 1)) --export=ALL,RESTEER_SHARDS=$n,RESTEER_ROOT=$ROOT $0 shard $*"
        echo "sbatch --dependency=afterok:JOBID --export=ALL,RESTEER_SHARDS=$n,RESTEER_ROOT=$ROOT $0 merge $*"
        exit 0
    fi
    jid=$(sbatch --parsable --array=0-$((n - 1)) --export=ALL,RESTEER_SHARDS="$n",RESTEER_ROOT="$ROOT" "$0" shard "$@")
    jid=${jid%%;*}                     # "<id>;<cluster>" on federated clusters
    mid=$(sbatch --parsable --dependency=afterok:"$jid" --export=ALL,RESTEER_SHARDS="$n",RESTEER_ROOT="$ROOT" "$0" merge "$@")
    echo "shards: job $jid (array 0-$((n - 1))), merge: job ${mid%%;*} -> $3/$2" >&2
    ;;
shard)
    [ $# -ge 3 ] || die "shard CKPT LABEL OUT [flags]: missing arguments"
    ckpt=$1 label=$2 out=$3; shift 3
    i=${SLURM_ARRAY_TASK_ID:-}
    n=${RESTEER_SHARDS:-${SLURM_ARRAY_TASK_COUNT:-}}
    [[ "$i" =~ ^[0-9]+$ ]] || die "shard: SLURM_ARRAY_TASK_ID is not set (run through: $0 submit N ...)"
    [[ "$n" =~ ^[1-9][0-9]*$ ]] || die "shard: the shard count is not set (RESTEER_SHARDS or SLURM_ARRAY_TASK_COUNT)"
    [ "$i" -lt "$n" ] || die "shard: array index $i is not below the shard count $n (use --array=0-$((n - 1)))"
    cd "$ROOT"
    run "$PY" tools/compare_policies.py --checkpoints "$ckpt" --labels "$label" --shard "$i/$n" \
        --private-port $((PORT_BASE + i % PORT_SPAN)) --out "$out/shard-$i" "$@"
    ;;
merge)
    [ $# -ge 3 ] || die "merge CKPT LABEL OUT [flags]: missing arguments"
    label=$2 out=$3
    n=${RESTEER_SHARDS:-}
    [[ "$n" =~ ^[1-9][0-9]*$ ]] || die "merge: RESTEER_SHARDS (the shard count) is not set"
    cd "$ROOT"
    dirs=()
    for ((i = 0; i < n; i++)); do dirs+=("$out/shard-$i/$label"); done
    run "$PY" tools/merge_eval.py "${dirs[@]}" --out "$out/$label"
    ;;
*)
    die "unknown mode '$mode' (submit, shard or merge)"
    ;;
esac
