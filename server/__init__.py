"""occdiff.server: serving only: engine, batcher, HTTP app, Zenoh service, settings, metrics and the ``serve``
composition root. The model it serves is :mod:`occdiff.model`. Imports shared, model, torch and diffusers;
never the client."""
