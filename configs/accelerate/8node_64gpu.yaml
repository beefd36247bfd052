# 8 nodes x 8 GPUs = 64 ranks, for HSDP (pass dist.mesh=hsdp: replicate across the 8 nodes,
# shard within each node's 8 GPUs). machine_rank and main_process_ip come from the command
# line on each node (launch/slurm/stage1.sbatch passes SLURM's node rank and master address).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 8
num_processes: 64
machine_rank: 0
main_process_ip: null
main_process_port: 29500
gpu_ids: all
main_training_function: main
mixed_precision: "no"
rdzv_backend: c10d
same_network: false  # so that accelerate hands torchrun the c10d rendezvous endpoint main_process_ip:port
