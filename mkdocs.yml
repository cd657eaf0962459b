# The documentation site: `make docs` builds it into build/site/ (`mkdocs build --strict`), `mkdocs
# serve` previews it. Pages are in docs/; the parameter table, the API reference, the tutorials
# (the notebooks) and the measurement logs are generated at build time by docs/gen_pages.py
# from the code and the files they live in, so the site cannot drift from them.
site_name: dctjax
site_description: Differentiable simulation of gear shifts in dual-clutch-transmission powertrains (JAX, diffrax)
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  gen_pages.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_pages.py
  - literate-nav:
      nav_file: SUMMARY.md
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            # The docstrings are prose with `code` spans, not Google or NumPy sections.
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_bases: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            separate_signature: true
            show_signature_annotations: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials: tutorials/
  - Jobs:
      - Simulate and reproduce the paper: reproduction.md
      - Optimise a shift: jobs/optimise.md
      - Calibrate against measurements: jobs/calibrate.md
      - Monte-Carlo over the chamfer alignment: jobs/montecarlo.md
      - Shift types and manoeuvres: jobs/manoeuvres.md
  - How the model is built:
      - Package layout: layout.md
      - Design: design.md
      - Friction laws: friction.md
      - Performance: performance.md
  - Parameters: parameters.md
  - Measurements:
      - Benchmark log: benchmarks.md
      - Optimisation studies: optimise-studies.md
  - API reference: reference/
