# Train the CPU-sized GameFormer on a laptop (2 cores): paper schedule, fewer epochs.
#
#   gradcurriculum train --schedule configs/train_cpu.yaml --data data/synth --seed 3407 --out runs/cpu/uniform/seed=3407
#
# Any key below can be overridden on the command line as key=value, e.g. `epochs=3 batch_size=4`.
# Keys: see gradcurriculum.config.TrainConfig.
schedule: paper          # start from the paper schedule (AdamW 1e-4 / 1e-4, x0.5 every lr_step_epochs)
preset: cpu              # planner preset: paper (9.96M parameters), cpu, tiny
epochs: 10
batch_size: 8
accumulate: 4            # effective batch 32, as in the paper
lr: 1.0e-4
weight_decay: 1.0e-4
lr_schedule: step
lr_step_epochs: 5
lr_gamma: 0.5
grad_clip: 5.0
weighting: loss          # loss | sampling
precision: 32-true       # or bf16-mixed on CPU; 16-mixed needs CUDA
deterministic: true
num_workers: 0
