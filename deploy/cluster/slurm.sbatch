#!/usr/bin/env bash
# An omt cluster run on Slurm as one heterogeneous job (docs/cluster.md): group 0 is the learner (one
# task), group 1 the actor hosts (one task per node, each running this node's Zenoh router and
# OMT_ACTORS_PER_HOST actors through deploy/cluster/actor.sh --host-router). Before the time limit
# Slurm sends USR1 (--signal): the learner writes its checkpoint, the job requeues itself, and the next
# start resumes from that checkpoint (learner.sh adds --resume when the run folder holds one).
#
#   sbatch deploy/cluster/slurm.sbatch      (from the omt checkout, on a shared file system)
# Environment (export before sbatch, or edit the defaults below):
#   OMT_CONFIG           the run's config (default config/cluster.toml of this checkout)
#   OMT_RUN_DIR          the run folder, fixed so that a requeued job resumes (default runs/slurm-<job id>)
#   OMT_CERTS            make-certs.sh's --out folder without its ca/ (refused when ca/ca.key is there): the
#                        learner task reads learner/, actor task i reads host-i/ only. The learner
#                        certificate must name the learner node, e.g. make-certs.sh --learner-host
#                        '*.cluster.example.org' or every node of the partition, and --host 0:0-15
#                        --host 1:16-31 ... (one per actor node)
#   OMT_DOMAIN           appended to the learner's short node name to match its certificate (e.g.
#                        .cluster.example.org; default none)
#   OMT_ACTORS_PER_HOST  actors per actor node (default 16: one per core of a 16-core node)
#SBATCH --job-name=omt
#SBATCH --time=24:00:00
#SBATCH --signal=B:USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=omt-%j.log
#SBATCH --nodes=1 --ntasks=1 --cpus-per-task=8 --mem=16G
#SBATCH hetjob
#SBATCH --nodes=2 --ntasks-per-node=1 --cpus-per-task=16 --mem=32G
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-.}"
export OMT_CONFIG="${OMT_CONFIG:-config/cluster.toml}"
export OMT_RUN_DIR="${OMT_RUN_DIR:-runs/slurm-${SLURM_JOB_ID}}"
export OMT_CERTS="${OMT_CERTS:-certs}"
export OMT_ACTORS_PER_HOST="${OMT_ACTORS_PER_HOST:-16}"
# The CA's key mints certificates: it stays on the admin machine, never where a task can read it.
if [[ -e "$OMT_CERTS/ca/ca.key" ]]; then
  echo "omt slurm: $OMT_CERTS/ca/ca.key is readable by every task (fix: keep make-certs.sh's ca/ folder off the cluster; copy only learner/ and host-*/)" >&2
  exit 1
fi
learner_node="$(scontrol show hostnames "$SLURM_JOB_NODELIST_HET_GROUP_0" | head -n 1)"
learner="tls/${learner_node}${OMT_DOMAIN:-}:7447"
echo "omt slurm: job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}), learner $learner, run $OMT_RUN_DIR"

srun --het-group=0 --kill-on-bad-exit=0 deploy/cluster/learner.sh --certs "$OMT_CERTS/learner" &
learner_step=$!
# SLURM_PROCID of each actor task (0, 1, ...) is the host index: certificate host-<index>, actor ids
# index*OMT_ACTORS_PER_HOST onwards.
srun --het-group=1 --kill-on-bad-exit=0 deploy/cluster/actor.sh --connect "$learner" --host-router \
  --actors "$OMT_ACTORS_PER_HOST" &
actor_step=$!

requeue=0
on_limit() {
  echo "omt slurm: time limit near: checkpoint and requeue"
  requeue=1
  # srun passes SIGTERM on to its tasks: the learner checkpoints and exits, the actors stop.
  kill -TERM "$learner_step" "$actor_step" 2>/dev/null || true
}
trap on_limit USR1
# The learner ends the job: when its frame budget is spent, or after the signal above.
while kill -0 "$learner_step" 2>/dev/null; do wait "$learner_step" || true; done
kill -TERM "$actor_step" 2>/dev/null || true
wait "$actor_step" || true
if [[ "$requeue" == 1 ]]; then
  scontrol requeue "$SLURM_JOB_ID"
fi
