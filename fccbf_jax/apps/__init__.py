"""Applications built on the library: the ``fccbf-jax`` command (:mod:`.cli`),
the paper's scenarios (:mod:`.scenarios`), the reproduction
(:mod:`.reproduce`, :mod:`.reproduce_mjx`), Monte Carlo (:mod:`.montecarlo`),
params files (:mod:`.params_io`) and plots (:mod:`.plotting`).
Nothing is imported here (the plots load matplotlib)."""
