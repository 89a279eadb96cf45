site_name: jaxusv
site_description: RC and NTTC region tracking of the CyberShip II surface vessel, simulated at scale with JAX
docs_dir: docs
site_dir: site
strict: true
repo_name: jaxusv

theme:
  name: material
  font: false  # system fonts: no request to a font service
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

exclude_docs: |
  hooks/
  scripts/

hooks:
  - docs/hooks/generated.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

extra_css:
  - stylesheets/extra.css

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_roles.py:SphinxRoles
            line_length: 88
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 3
            docstring_style: sphinx
            members_order: source
            show_signature_annotations: true
            separate_signature: true

nav:
  - Home: index.md
  - Usage:
      - Getting started: usage/getting_started.md
      - Integration modes: usage/integration_modes.md
      - Monte Carlo: usage/monte_carlo.md
      - Gain tuning: usage/tuning.md
      - Your own controller: usage/your_controller.md
      - Reproducing the paper: usage/reproducing_the_paper.md
  - Reference:
      - Configuration: reference/config.md
      - Command line: reference/cli.md
      - Python API: reference/api.md
  - Theory:
      - Overview: theory/index.md
      - The model: MODEL.md
      - Tuning derivations: TUNING.md
  - Results:
      - Overview: results/index.md
      - Table 2: results/table2.md
      - Step-size convergence: results/convergence.md
      - Gain tuning: results/tuning.md
      - Benchmarks: results/benchmarks.md
  - Examples:
      - Overview: examples/index.md
      - Paper reproduction: examples/01_paper_reproduction.md
      - Monte Carlo: examples/02_monte_carlo.md
      - Gain tuning: examples/03_gain_tuning.md
      - Your own controller: examples/04_your_controller.md
  - Development:
      - Architecture: development/architecture.md
      - Performance: development/performance.md
      - Testing: development/testing.md
      - Changelog: changelog.md
