site_name: softforce
site_description: Differentiable MuJoCo MJX simulation and data-driven force control of a UR10 pressing into a sponge
docs_dir: docs
site_dir: site
strict: true
# Pages are linked relative to each other; the site works from a folder or a server.
use_directory_urls: false

theme:
  name: material
  font: false  # the system's fonts: the site asks nothing of the network (MathJax too is local, below)
  features:
    - navigation.sections
    - navigation.top
    - navigation.indexes
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

extra_css:
  - stylesheets/extra.css

# MathJax is part of the site (docs/hooks/mathjax_offline.py, from the docs extra): equations render offline.
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-mml-chtml.js

hooks:
  - docs/hooks/mathjax_offline.py

exclude_docs: |
  hooks/

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # Types live in the names and docstrings (units), not in annotations everywhere.
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            separate_signature: true
            show_signature_annotations: false
            merge_init_into_class: true
            docstring_section_style: table
            heading_level: 2

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts:
      - Conventions, contact, controllers, metrics: concepts.md
      - "Plants: the UR10 in MJX and the axis plant": plants.md
      - The neural sponge model: neural_model.md
      - Determinism, resuming and numerical health: determinism.md
  - How-tos:
      - Train on your own robot logs: howto/train-on-your-logs.md
      - Run a gain sweep: howto/gain-sweep.md
      - Tune gains by gradient: howto/tune.md
      - Identify a sponge: howto/identify.md
      - Calibrate the simulated cell to your robot: howto/calibrate-your-cell.md
      - On a GPU, several GPUs or hosts: howto/gpu-and-multi-gpu.md
      - Rerun without recompiling: howto/fast-reruns.md
      - Take a controller to a real UR10: robot.md
      - Render a rollout to GIF or MP4: render.md
  - The study in simulation:
      - Reproduction: reproduction.md
      - "Tables: paper scale, H200, study cell (latest code)": results/reproduce_paper_h200_cached_tables.md
      - "Tables: paper scale, H100, study cell": results/reproduce_paper_h100_study_tables.md
      - "Tables: CPU run, study cell": results/reproduce_cpu_study_tables.md
      - "Tables: CPU run, ideal cell": results/reproduce_cpu_ideal_tables.md
      - "Actor-critic variants: paper budget, H100, study cell": results/ac_variants_paper_h100_study.md
      - "Actor-critic variants: CPU, study cell": results/ac_variants_cpu_study.md
      - "Actor-critic variants: CPU, ideal cell": results/ac_variants_cpu_ideal.md
      - "Superseded: paper scale, H100 (earlier protocol)": results/reproduce_paper_h100_final_tables.md
      - "Superseded: paper scale, H100, first run": results/reproduce_paper_h100_tables.md
      - "Superseded: paper scale, H200": results/reproduce_paper_h200_tables.md
  - Beyond the study:
      - Sweeps, tuning, identification, population: beyond.md
      - "Calibration: the whole cell from a log": calibration.md
      - "Population actor-critic, H100, study cell": results/population_ac_h100_study.md
      - "Superseded: population actor-critic, CPU": results/population_ac_cpu.md
      - "Robustness, CPU": results/robustness_cpu.md
  - Performance: performance.md
  - "Architecture: the library and the jobs": architecture.md
  - Dependencies: dependencies.md
  - API reference:
      - api/index.md
      - Physics:
          - Contact laws: api/contact.md
          - Plants: api/plants.md
          - Sensors and faults: api/sensors.md
          - Cells: api/cells.md
          - UR10: api/ur10.md
      - Signals and data:
          - References: api/trajectories.md
          - Filters: api/signal.md
          - Logs: api/logs.md
          - Robot recordings: api/logformats.md
          - Dataset: api/dataset.md
          - Data collection: api/collect.md
          - Synthetic logs: api/synthetic.md
      - Neural model:
          - Model: api/model.md
          - Training: api/training.md
          - Optimiser settings: api/optim.md
          - Checkpoints: api/checkpoint.md
          - Training job: api/train.md
      - Control:
          - Controllers: api/control.md
          - Closed loop: api/rollout.md
          - Metrics: api/metrics.md
          - Real-time loop: api/online.md
          - Robots: api/robot.md
      - Experiments:
          - The study's definitions: api/study.md
          - The job runner: api/runner.md
          - Batched evaluation: api/evaluate.md
          - Findings: api/findings.md
          - The report: api/report.md
          - Actor-critic variants: api/ac_variants.md
          - The study: api/reproduce.md
          - Sweeps: api/sweep.md
          - Gradient tuning: api/tune.md
          - Identification: api/identify.md
          - Cell calibration: api/calibrate.md
          - Population actor-critic: api/population.md
          - Robustness: api/robustness.md
          - Rendering: api/render.md
          - Plots: api/plots.md
      - Infrastructure:
          - Command line: api/cli.md
          - Configuration: api/config.md
          - Errors: api/errors.md
          - Timing: api/timing.md
          - Compiling: api/compiling.md
          - Assets: api/assets.md
