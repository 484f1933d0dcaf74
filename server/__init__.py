"""occdiff.server: the GPU-side half: model loading, sampler, batcher, engine, HTTP app, Zenoh service,
training. Imports shared, torch and diffusers; never the client."""
