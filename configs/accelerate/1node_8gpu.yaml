# One node, 8 GPUs, one rank per GPU. Precision and sharding are set by the awam_dist config
# (dist.param_dtype, dist.mesh), not here: accelerate only starts the ranks.
#   accelerate launch --config_file configs/accelerate/1node_8gpu.yaml launch/stage1.py --config configs/model/awam_5b.yaml
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
machine_rank: 0
num_processes: 8
gpu_ids: all
main_training_function: main
mixed_precision: "no"
rdzv_backend: static
main_process_port: 0  # a free port per launch, so that two runs on one machine never meet
same_network: true
