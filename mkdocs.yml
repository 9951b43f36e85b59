# The manual: `mkdocs build --strict` (scripts/test.sh runs it, so a broken link or reference fails CI);
# `mkdocs serve` to read it while editing. What each library does here: docs/architecture.md, "Libraries, and why".
site_name: canloop
site_description: Distributed adaptive control over CAN, the variable sampling-to-actuation delay as fractional dead time
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
hooks:
  - docs/hooks/api_tree.py
exclude_docs: |
  hooks/
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.apidocs]  # laid out by docs/hooks/api_tree.py
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_submodules: false
            members_order: source
            heading_level: 2
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your own loop:
      - "Tutorial: your own loop": tutorial.md
      - The loop file and the examples: loops.md
  - The paper and its readings: paper.md
  - Sweeps and maps:
      - Sweeps and maps: sweeps.md
      - The batch engine: batch.md
  - Networks of loops: networks.md
  - The bus, SocketCAN and the guest: bus.md
  - Recording, replay and the live view: recording.md
  - The real processes: processes.md
  - Cost, compensators and the optimum:
      - Cost and compensators: cost.md
      - Every method against the optimum: optimum.md
  - Diagnosis: diagnosis.md
  - Faults and security: faults.md
  - Benchmarks: benchmarks.md
  - Architecture: architecture.md
  - Development:
      - Development: development.md
      - Packaging, the wheel and the examples: packaging.md
  - API reference:
      - The loop and its configuration: reference/config.md
      - The nodes: reference/nodes.md
      - The plant: reference/plant.md
      - The bus: reference/busconf.md
      - The runtimes: reference/runtimes.md
      - Analysis and diagnosis: reference/analysis.md
      - Networks: reference/network.md
