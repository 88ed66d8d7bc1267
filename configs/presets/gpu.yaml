# One CUDA GPU trains the encoder and the policies.
# Explicit `gpu`, not `auto`: a machine without one fails at once instead of training on the CPU for days.
encoder:
  accelerator: gpu
policy:
  train:
    accelerator: gpu
    bf16: true        # bf16 autocast: less memory, faster matmuls (Ampere or newer)
    compile: true     # torch.compile the action head; the first epoch pays the compile time
