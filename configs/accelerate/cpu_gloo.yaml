# One CPU machine, 2 gloo ranks. accelerate only launches: it starts the ranks through torchrun,
# and awam_dist sets up gloo and FSDP2 itself (accelerate's MULTI_CPU mode expects mpirun, and its
# Accelerator never turns FSDP on for a CPU run; see docs/design.md#accelerate-on-cpu).
#   accelerate launch --config_file configs/accelerate/cpu_gloo.yaml launch/stage1.py --config configs/stage1_toy.yaml
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
use_cpu: false
num_machines: 1
machine_rank: 0
num_processes: 2
gpu_ids: all
main_training_function: main
mixed_precision: "no"
rdzv_backend: static
main_process_port: 0  # a free port per launch, so that two runs on one machine never meet
same_network: true
