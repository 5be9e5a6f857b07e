site_name: rehab_ilc
site_description: Iterative learning and adaptive iterative-learning impedance control for rehabilitation robots
repo_url: https://github.com/rehab-ilc/rehab_ilc
docs_dir: docs
strict: true
theme:
  name: material
  font: false  # the system's fonts: the pages load nothing from the network
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Theory: theory.md
  - Controllers: controllers.md
  - The patient, the cuff and the muscles: patient.md
  - Presets:
      - paper: presets/paper.md
      - robust: presets/robust.md
      - impedance: presets/impedance.md
      - impedance-pam: presets/impedance-pam.md
  - Batches and speed: batches.md
  - Studies and gain tuning: studies.md
  - Therapy sessions: therapy.md
  - The real-time loop: realtime.md
  - The NI-DAQmx backend: daq.md
  - The CANopen backend: canopen.md
  - IMU angles: imu.md
  - Configuration: configuration.md
  - Outputs: outputs.md
  - Decisions on the paper: decisions.md
  - Benchmarks: benchmarks.md
  - Mutation testing: mutation.md
  - Architecture: architecture.md
  - API reference: api.md
  - Changelog: changelog.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
extra_javascript:
  - javascripts/mathjax.js
  # MathJax 3.2.2 (Apache 2.0), its TeX-to-SVG build with every TeX extension: the pages' equations
  # need no network and no font files
  - javascripts/vendor/mathjax/tex-svg-full.js
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: numpy
            extensions:
              - docs/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
