"""Networks and their training: correspondence encoder, diffusion policy, checkpoints."""
