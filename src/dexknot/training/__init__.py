"""Training both networks: Lightning modules, fit loops, EMA and checkpoints.

``encoder_module`` / ``train_encoder`` / ``encoder_stage`` fit the correspondence encoder
(stage ``train_encoder``); ``policy_module`` / ``train_policy`` fit a diffusion policy (stage
``train_policy@<method>``); ``checkpoint`` writes and reads policy folders (safetensors);
``optim`` is the (fused) AdamW of both.
"""
