site_name: fccbf-jax
site_description: Differentiable force-constrained control barrier functions for robot manipulators, in JAX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Getting started: getting_started.md
  - The method:
      - The paper reproduced: reproduce.md
      - "Unknown surfaces: overview": robust_overview.md
      - The robust barrier: robust_barrier.md
      - The robot's loop: real_loop.md
      - Conventions: conventions.md
  - Users:
      - Gain tuning and Monte Carlo: tuning_montecarlo.md
      - Tuning methods compared: tuning.md
      - MuJoCo MJX and your own plant: mjx.md
      - Any arm: arms.md
      - Using the library: library.md
      - The 1 kHz step: realtime.md
  - Engineering:
      - Performance: performance.md
      - Reliability: reliability.md
      - Layout: architecture.md
      - API: api.md
      - Changelog: changelog.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            heading_level: 3
validation:
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
