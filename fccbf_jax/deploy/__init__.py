"""The controller in a user's own loop: an ahead-of-time compiled flat step and
its ``jax.export`` file (:mod:`.realtime`, reloaded by
:mod:`.exported_runtime` with only ``jax``), and a plain-NumPy reference step
(:mod:`.numpy_step`)."""
