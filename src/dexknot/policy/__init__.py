"""The diffusion policies: networks (DiT, U-Net, observation encoders, ``diffusion_policy``),
the processor (normaliser, windows, closed-loop inputs), the demos-stage preprocessing and
the receding-horizon controller. Training is in :mod:`dexknot.training`."""
