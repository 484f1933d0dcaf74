"""occdiff.model: the diffusion model that serving, training and evaluation share: U-Net presets, inputs and
the model card (``unet``), the geometric prior (``prior``), the inpainting sampler (``sampler``) and how the
network is put on a device (``devices``). Imports shared, torch and diffusers; never the server or the client."""
