#!/usr/bin/env bash
# ActiveNav on a SLURM allocation with Ray (docs/deployment.md, "A Ray cluster"): a Ray head on the first
# node, a worker on each of the others, then one experiment with --ray auto. The workspace (--out) must be on
# a filesystem every node mounts. Submit with:   sbatch deploy/slurm.sh
#SBATCH --job-name=activenav
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=12:00:00
set -euo pipefail

nodes=($(scontrol show hostnames "$SLURM_JOB_NODELIST"))
head=${nodes[0]}
port=6379
srun --nodes=1 --ntasks=1 -w "$head" ray start --head --port=$port --num-cpus="$SLURM_CPUS_PER_TASK" --block &
sleep 20
for node in "${nodes[@]:1}"; do
  srun --nodes=1 --ntasks=1 -w "$node" ray start --address="$head:$port" --num-cpus="$SLURM_CPUS_PER_TASK" --block &
done
sleep 20

export RAY_ADDRESS="$head:$port"
activenav-research reproduce table2 --scale paper --ray auto --out "$PWD/runs/reproduce-paper" --resume
