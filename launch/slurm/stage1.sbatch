#!/bin/bash
# Stage I on 8 nodes x 8 GPUs with HSDP (replicate across nodes, shard within a node).
#   mkdir -p logs && sbatch launch/slurm/stage1.sbatch [key=value ...]   (extra arguments are config overrides)
# Stage II through the same script:
#   ENTRY=launch/stage2.py CONFIG=configs/stage2_robocasa.yaml sbatch launch/slurm/stage1.sbatch
# Restarts: torchrun (under accelerate) restarts all ranks up to 3 times after a failure; every
# restart resumes from the newest complete checkpoint (run.resume=auto).
#SBATCH --job-name=awam-stage1
#SBATCH --nodes=8
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=96
#SBATCH --exclusive
#SBATCH --output=logs/%x-%j.out
set -euo pipefail

ENTRY=${ENTRY:-launch/stage1.py}
CONFIG=${CONFIG:-configs/stage1_paper.yaml}
MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
MASTER_PORT=${MASTER_PORT:-29500}
export OMP_NUM_THREADS=8
# Restarted workers must not read the failed attempt's addresses from torchelastic's shared store
# (pytorch#135712); on one node awam_dist isolates attempts itself, across nodes this does it.
export TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1

srun --kill-on-bad-exit=1 bash -c "accelerate launch \
  --config_file configs/accelerate/8node_64gpu.yaml \
  --num_machines $SLURM_NNODES --num_processes $((SLURM_NNODES * 8)) \
  --machine_rank \$SLURM_NODEID --main_process_ip $MASTER_ADDR --main_process_port $MASTER_PORT \
  --max_restarts 3 \
  $ENTRY --config $CONFIG dist.mesh=hsdp $*"
