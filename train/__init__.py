"""occdiff.train: training the occupancy diffusion U-Net (``occdiff train``): the training loop and its
command (``trainer``), cubes from a dataset with augmentation and hidden observations (``data``), and
validation during training with the server's own sampler (``validation``). Imports shared, model, sim's
dataset format, torch and diffusers; never the server or the client."""
