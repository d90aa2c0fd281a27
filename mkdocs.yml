# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (CI runs it) or `mkdocs serve`.
site_name: maxentdp
site_description: Online maximum-entropy reinforcement learning with diffusion policies (MaxEntDP) in JAX
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.suggest

# Broken links, anchors and references fail `mkdocs build --strict`.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - docs/hooks.py  # the figures of benchmarks/data/ served under figures/
exclude_docs: |
  hooks.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            heading_level: 3
            show_if_no_docstring: false
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Command line: cli.md
      - Configuration: configuration.md
      - Python API: api.md
      - Reproducing the study: reproducing.md
      - Reports: report.md
      - Running on a cluster: cluster.md
  - How it works:
      - Algorithm: algorithm.md
      - "Why diffusion: the multi-goal task": multigoal.md
      - Metrics: metrics.md
      - Reliability: reliability.md
  - Results:
      - Overview: results/index.md
      - MuJoCo at 100k steps: results/mujoco-100k.md
      - MuJoCo with the exact density: results/mujoco-100k-exact.md
      - The quickstart and the fast preset: results/fast-preset.md
      - The lite preset's estimators: results/fidelity.md
      - How narrow QNE makes a policy: results/qne-floor.md
      - Update step: results/update-step.md
      - Whole training and memory: results/train-speed.md
      - Several seeds in one process: results/multi-seed.md
      - Matrix-product precision: results/precision.md
      - CrossQ critics and the exact DDIM density: results/crossq.md
      - The test suite: results/test-suite.md
  - Development: development.md
